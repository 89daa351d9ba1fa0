"""Session-wide settings: the compiled NMPC's cache (edge_service.codegen) in a temporary folder for the whole
session, so each NMPC configuration is compiled once per test session (subprocesses inherit it) and the user's
cache is never touched."""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def mpc_cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("mpc-cache")
    old = os.environ.get("UAVEDGE_CACHE_DIR")
    os.environ["UAVEDGE_CACHE_DIR"] = str(path)
    yield path
    if old is None:
        os.environ.pop("UAVEDGE_CACHE_DIR", None)
    else:
        os.environ["UAVEDGE_CACHE_DIR"] = old
