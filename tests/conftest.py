"""Session-wide settings: the compiled NMPC's cache (edge_service.codegen) in a temporary folder for the whole
session, so each NMPC configuration is compiled once per test session (subprocesses and pytest-xdist's workers
share it) and the user's cache is never touched."""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def mpc_cache(tmp_path_factory):
    if os.environ.get("PYTEST_XDIST_WORKER"):  # one cache for all the workers (its writes are locked and atomic)
        path = tmp_path_factory.getbasetemp().parent / "mpc-cache"
        path.mkdir(exist_ok=True)
    else:
        path = tmp_path_factory.mktemp("mpc-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("UAVEDGE_CACHE_DIR", str(path))
        yield path


@pytest.fixture(scope="session", autouse=True)
def wide_error_boxes():
    """The CLIs' error boxes (rich, 80 columns when not on a terminal) wrap a long message at a place that depends
    on the temporary path's length (longer under pytest-xdist's workers); the tests read the messages whole."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("COLUMNS", "240")
        yield
