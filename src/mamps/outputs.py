"""Where a command writes: one rule for every output, never overwritten without `force`.

`mamps train`, `mamps evaluate`, `mamps reproduce` and `mamps demo` all claim their outputs
here, so they refuse in the same words with the same exception, `OutputExistsError`.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable
from pathlib import Path


class OutputExistsError(ValueError):
    """An output exists and the command was not told to replace it (`--force`)."""


def output_folder(path: Path, force: bool = False, alternative: str = "") -> Path:
    """Make `path` an empty folder: create it, or with `force` replace what is there.

    A non-empty folder (or a file) at `path` raises `OutputExistsError` unless `force`;
    `alternative` adds another way out to the message (", or --resume to continue its run").
    A folder that holds the current directory is never deleted.
    """
    path = Path(path)
    occupied = path.exists() and (not path.is_dir() or any(path.iterdir()))
    if occupied and not force:
        raise OutputExistsError(
            f"refusing to overwrite {path}: it already exists and is not empty; pass --force "
            f"to replace it{alternative}."
        )
    if occupied:
        if Path.cwd().resolve().is_relative_to(path.resolve()):
            raise OutputExistsError(
                f"refusing to replace {path}: it holds the current directory; pass another "
                "output folder."
            )
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    path.mkdir(parents=True, exist_ok=True)
    return path


def output_files(paths: Iterable[Path | None], force: bool = False) -> list[Path]:
    """Check that the given output files (None: not asked for) may be written.

    Existing files raise `OutputExistsError` unless `force`; missing parent folders are
    created. Returns the paths asked for.
    """
    wanted = [Path(p) for p in paths if p is not None]
    existing = [str(p) for p in wanted if p.exists()]
    if existing and not force:
        raise OutputExistsError(
            f"refusing to overwrite {', '.join(existing)}: "
            f"{'it already exists' if len(existing) == 1 else 'they already exist'}; pass "
            "--force to replace it."
        )
    for p in wanted:
        if p.is_dir():
            raise OutputExistsError(f"{p} is a folder; pass a file name.")
        p.parent.mkdir(parents=True, exist_ok=True)
    return wanted
