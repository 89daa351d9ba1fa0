"""edge_service.builds: one build per (solver, horizon, keep-out setting), and no reader waits for a build."""

import threading

import pytest

from edge_service import builds


class _SlowBuild:
    """Stands in for CompiledNmpc: its construction runs until the test lets it finish."""

    entered = threading.Event()
    release = threading.Event()
    made = 0

    def __init__(self, solver, horizon, dt, zones=0):
        type(self).made += 1
        type(self).entered.set()
        assert type(self).release.wait(30), "the test never released the build"
        self.backend, self.hpipm = "sx", None


@pytest.fixture
def slow_build(monkeypatch):
    import edge_service.mpc

    _SlowBuild.entered, _SlowBuild.release, _SlowBuild.made = threading.Event(), threading.Event(), 0
    monkeypatch.setattr(edge_service.mpc, "CompiledNmpc", _SlowBuild)
    monkeypatch.setattr(builds, "_BUILDS", {})
    yield _SlowBuild
    _SlowBuild.release.set()


def _in_thread(fn, *args):
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("value", fn(*args)), daemon=True)
    t.start()
    return t, out


def test_what_was_built_is_read_while_a_build_runs(slow_build):
    """The edge's stats read the builds every second on its event loop: they must not wait for a build in a
    solver thread (they did: a zone mission's build froze the worker's loop and its heartbeat, and a loaded
    machine's supervisor killed it as hung)."""
    slow_build.release.set()
    builds.shared_build("ipopt", 7, 0)  # one build done
    slow_build.release.clear()
    slow_build.entered.clear()
    builder, built = _in_thread(builds.shared_build, "ipopt", 7, 1)
    assert slow_build.entered.wait(10)
    reader, read = _in_thread(builds.mpc_backend, "ipopt", 7)
    reader.join(10)
    assert not reader.is_alive(), "mpc_backend waited for the build in progress"
    assert read["value"] == "sx"  # the finished build; the one in progress is not in the table yet
    assert builder.is_alive()
    slow_build.release.set()
    builder.join(10)
    assert not builder.is_alive() and built["value"][0].backend == "sx"


def test_concurrent_callers_share_one_build(slow_build):
    """Two sessions asking for the same build at once: the second waits for the first's, and no second is made."""
    first, a = _in_thread(builds.shared_build, "rti", 9, 1)
    assert slow_build.entered.wait(10)
    second, b = _in_thread(builds.shared_build, "rti", 9, 3)  # any zone count > 0 is the same build
    slow_build.release.set()
    first.join(10)
    second.join(10)
    assert a["value"] is b["value"] and slow_build.made == 1
