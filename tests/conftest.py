"""Session setup: the `mamps` command's CPU settings, one JAX compilation cache for the whole
run, and the hypothesis profiles.

The suite runs under `mamps.configure_cpu()`, as the `mamps` command and the benchmarks do
(tests/test_cli.py checks in fresh interpreters that `import mamps` alone changes nothing).

Most of the suite's time is XLA compilation, and many tests build the same program (the
same world, policy and shield in an episode, a trainer iteration, a decision batch) as
separate Python closures, which JAX's in-memory cache cannot tell apart. The persistent
cache is keyed on the compiled program itself, so each distinct program compiles once per
run, across tests, modules and pytest-xdist workers.

The cache lives in `MAMPS_TEST_JAX_CACHE` when that is set (the Makefile points it into
.pytest_cache, so a second `make test` reuses the first one's programs), else in a fresh
temporary folder for this run. JAX keys every entry on the program itself, its compile
options, the XLA flags and the jax/jaxlib versions, so a kept cache serves only programs
identical to the ones it would compile.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import tempfile

import jax
from hypothesis import settings

import mamps

mamps.configure_cpu()  # before this process's first computation

CACHE_ENV = "MAMPS_TEST_JAX_CACHE"
COMPILE_LOG_ENV = "MAMPS_TEST_COMPILE_LOG"
"""Where set, each worker appends `test id <TAB> program <TAB> XLA compile seconds` for every
program it compiles (not cache hits) to `$MAMPS_TEST_COMPILE_LOG.<worker>`: where the suite's
time goes (docs/tests.md)."""
KEPT_CACHE_BYTES = 2 * 2**30
"""A kept cache larger than this is emptied when a run starts (JAX's own bound,
`jax_compilation_cache_max_size`, needs the `filelock` package)."""
_OWNED: list[str] = []  # a temporary cache this process made (and removes at the end)


def _cache_dir() -> str:
    path = os.environ.get(CACHE_ENV, "")
    if not path:
        path = tempfile.mkdtemp(prefix="mamps-jax-cache-")
        _OWNED.append(path)
        os.environ[CACHE_ENV] = path  # pytest-xdist workers start after this and inherit it
    elif _size(path) > KEPT_CACHE_BYTES:  # a kept cache that grew past its bound starts again
        shutil.rmtree(path, ignore_errors=True)
    os.makedirs(path, exist_ok=True)
    return os.path.abspath(path)  # JAX opens it at the first compile, wherever the cwd is then


def _size(path: str) -> int:
    if not os.path.isdir(path):
        return 0
    return sum(entry.stat().st_size for entry in os.scandir(path) if entry.is_file())


jax.config.update("jax_compilation_cache_dir", _cache_dir())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every program
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # of any size

# Hypothesis: no deadline (an example's first call compiles, a later one may not), and the
# example counts the tests set themselves.
settings.register_profile("mamps", deadline=None)
settings.load_profile("mamps")


_COMPILED = re.compile(r"Finished XLA compilation of (.*?) in ([0-9.e-]+) sec")


class _CompileLog(logging.Handler):
    def __init__(self, path: str) -> None:
        super().__init__(logging.DEBUG)
        self.file = open(path, "a")  # noqa: SIM115 (open for the whole run)

    def emit(self, record: logging.LogRecord) -> None:
        found = _COMPILED.search(record.getMessage())
        if found:
            # pytest names the running test "<node id> (setup|call|teardown)" in the environment
            test = os.environ.get("PYTEST_CURRENT_TEST", "(collection)").rsplit(" ", 1)[0]
            self.file.write(f"{test}\t{found[1]}\t{found[2]}\n")
            self.file.flush()


if os.environ.get(COMPILE_LOG_ENV):
    _log = _CompileLog(
        f"{os.environ[COMPILE_LOG_ENV]}.{os.environ.get('PYTEST_XDIST_WORKER', 'main')}"
    )
    for _name in ("jax._src.dispatch", "jax._src.interpreters.pxla"):
        _logger = logging.getLogger(_name)
        _logger.setLevel(logging.DEBUG)  # JAX logs every compile at DEBUG (WARNING with
        _logger.addHandler(_log)  # jax_log_compiles)


def pytest_unconfigure(config: object) -> None:
    for path in _OWNED:
        shutil.rmtree(path, ignore_errors=True)
