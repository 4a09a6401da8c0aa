"""The suite's own machinery: tests that share an xdist_group run in one pytest-xdist worker.

Several modules keep an expensive compiled program or state batch in a module-level cache and
mark the tests that share it with one `xdist_group`, so that `--dist loadgroup` (the
Makefile's) runs them in one worker and the program compiles once. pytest-xdist 3.8 under
pytest 9.2 ignores the groups silently (xdist renames the node ids through an attribute
pytest 9 does not read; hence pytest-xdist >= 3.9 in pyproject.toml), which costs the suite
minutes without failing anything: these two tests fail if a group is split.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

GROUP = pytest.mark.xdist_group("suite_setup_probe")


def _shared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # each worker's basetemp is <run>/popen-gwN: its parent is the same for the whole run
    return tmp_path_factory.getbasetemp().parent / "xdist-group-probe"


def _worker(request: pytest.FixtureRequest) -> str:
    """This worker's id; the test is skipped outside `--dist loadgroup` (the Makefile's)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None or not request.config.getoption("loadgroup", False):
        pytest.skip("not under pytest-xdist's --dist loadgroup (the Makefile's)")
    return worker


@GROUP
def test_xdist_group_first(
    tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> None:
    _shared(tmp_path_factory).write_text(_worker(request))


@GROUP
def test_xdist_group_second_runs_after_the_first_in_the_same_worker(
    tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> None:
    worker = _worker(request)
    if not any(item.name == "test_xdist_group_first" for item in request.session.items):
        pytest.skip("the group's first test is not selected")
    probe = _shared(tmp_path_factory)
    assert probe.is_file(), "the group's first test has not run before this one"
    assert probe.read_text() == worker, "the group was split across workers"
