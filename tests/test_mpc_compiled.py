"""The compiled RTI step (edge_service.codegen + rti_hpipm.c): the same solutions as the rti-sx path, a cache that
is reused and keyed, the fallback without a compiler (it says so), independent controllers on one build, and
``rti-sx`` selectable wherever a solver is chosen. Correctness only: speed is `uavedge bench mpc`'s to print."""

import asyncio
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("casadi")

from edge_service import codegen, mpc
from edge_service.control import horizon_refs
from edge_service.mpc import COMPILED, SX, CompiledNmpc, Nmpc
from experiments.bench import closed_loop
from tests.waiting import json_event
from uavedge.keys import write_key
from uavedge.missions import Hover, by_name
from uavedge.params import CRAZYFLIE, DEFAULT_WEIGHTS, P_HOME

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
HAVE_CC = codegen.find_compiler() is not None
needs_cc = pytest.mark.skipif(not HAVE_CC, reason="no C compiler on this machine (the fallback is tested below)")


def _plans(controller, mission, states, t0, steps):
    """The plans of a cold start from each state, then ``steps - 1`` warm steps along the reference (same state)."""
    out = []
    for i, x in enumerate(states):
        controller.reset()
        for k in range(steps):
            sol = controller.solve(x, CRAZYFLIE.u_hover, horizon_refs(mission, t0 + i + 0.05 * k, controller.horizon))
            assert sol.ok
            out.append(sol.plan)
    return np.array(out)


@needs_cc
def test_compiled_controller_gives_the_rti_sx_plans(monkeypatch):
    """With tight QP tolerances, converged cold starts from three states off the figure-8 and the warm steps after
    them give the same plans on both paths to 1e-6."""
    monkeypatch.setattr(mpc, "QP_TOL", 1e-10)
    monkeypatch.setattr(mpc, "QP_ITER_MAX", 200)
    m = by_name("figure8")
    fast, base = Nmpc("rti", horizon=12), Nmpc("rti-sx", horizon=12)
    assert (fast.backend, base.backend) == (COMPILED, SX)
    rng = np.random.default_rng(3)
    states = []
    for t in (1.0, 4.0, 9.0):
        x = np.zeros(8)
        x[:3] = m.reference(t).p + rng.normal(0, 0.1, 3)
        x[3:6] = m.reference(t).v
        states.append(x)
    np.testing.assert_allclose(_plans(fast, m, states, 1.0, 3), _plans(base, m, states, 1.0, 3), atol=1e-6, rtol=0)


@needs_cc
@pytest.mark.parametrize("mission_name, zones, atol", [("figure8", 0, 1e-6), ("obstacles", 1, 1e-5)])
def test_compiled_step_solves_the_rti_sx_qp(monkeypatch, mission_name, zones, atol):
    """One SQP step from the same point (every 10th of a closed loop's linearisation points, flown by rti-sx):
    the compiled step's QP solution is the sx path's, with tight tolerances on both, to 1e-6. With zones to 1e-5:
    the exact penalty on the slacks makes that QP badly conditioned, and two interior point runs that both meet
    1e-10 residuals stop at feasible points whose objectives agree to ~1e-10 relative and whose variables differ by
    up to ~1e-5 (measured; HPIPM holds x_0 as an equality here, the conic as two bounds lb = ub)."""
    monkeypatch.setattr(mpc, "QP_TOL", 1e-10)
    monkeypatch.setattr(mpc, "QP_ITER_MAX", 200)
    m = by_name(mission_name)
    base = Nmpc("rti-sx", horizon=12, zones=zones)
    points = []
    solve_qp = base._rti

    def record(w, par, lbw, ubw, iterations):
        points.append((w.copy(), par.copy(), lbw, ubw))
        return solve_qp(w, par, lbw, ubw, iterations)

    base._rti = record
    closed_loop(base, m, 12.0)
    call = mpc._CompiledCall(CompiledNmpc("rti", horizon=12, zones=zones).step)
    worst = 0.0
    for w, par, lbw, ubw in points[1::10]:
        want, ok, _ = solve_qp(w, par, lbw, ubw, 1)
        assert ok
        call.w[:], call.x0[:], call.par[:] = w, w[: mpc.NA], par
        call.cfg[:] = (1e-10, 200, 0, 0, 0)  # no profile, primal warm start, no shift
        assert call() == 0 and call.info[0] == 0
        worst = max(worst, float(np.abs(call.w_out - want).max()))
    assert worst < atol, worst


@needs_cc
def test_compiled_closed_loop_tracks_like_rti_sx():
    """At the default tolerances the two paths fly the same circle to within 1 mm."""
    m = by_name("circle")
    runs = [closed_loop(Nmpc(s, horizon=15), m, 8.0) for s in ("rti", "rti-sx", "rti-primal")]
    for r in runs:
        assert r["ok"].all()
    np.testing.assert_allclose(runs[0]["x"][:, :3], runs[1]["x"][:, :3], atol=1e-3)
    np.testing.assert_allclose(runs[2]["x"][:, :3], runs[1]["x"][:, :3], atol=1e-3)


@needs_cc
def test_cache_is_reused_and_keyed(tmp_path):
    cache = tmp_path / "cache"
    n0 = codegen.compiles
    first = CompiledNmpc("rti", horizon=7, cache=cache)
    assert first.backend == COMPILED and first.built is not None and first.built.compiled
    assert codegen.compiles == n0 + 1
    again = CompiledNmpc("rti", horizon=7, cache=cache)  # same code: found, not compiled
    assert again.built is not None and not again.built.compiled and again.built.path == first.built.path
    assert codegen.compiles == n0 + 1
    other_n = CompiledNmpc("rti", horizon=8, cache=cache)
    heavier = dataclasses.replace(DEFAULT_WEIGHTS, q_x=tuple(2 * q for q in DEFAULT_WEIGHTS.q_x))
    other_w = CompiledNmpc("rti", horizon=7, weights=heavier, cache=cache)
    zoned = CompiledNmpc("rti", horizon=7, zones=1, cache=cache)
    keys = {b.built.key for b in (first, other_n, other_w, zoned)}
    assert len(keys) == 4 and codegen.compiles == n0 + 4
    assert sorted(p.name for p in cache.glob("rti-*.so")) == sorted(f"rti-{k}.so" for k in keys)
    # the cached object serves a solve
    c = first.controller()
    assert c.solve(np.array([*P_HOME, 0, 0, 0, 0, 0]), CRAZYFLIE.u_hover, horizon_refs(Hover(), 0.0, 7)).ok


def test_find_compiler_follows_cc(monkeypatch):
    monkeypatch.setenv("CC", "/nowhere/cc")
    assert codegen.find_compiler() is None  # $CC is never second-guessed
    monkeypatch.setenv("CC", "")
    assert codegen.find_compiler() is None
    if shutil.which("gcc"):
        monkeypatch.setenv("CC", "gcc -pipe")
        assert codegen.find_compiler() == ["gcc", "-pipe"]


def test_no_compiler_falls_back_in_process(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("CC", "/nowhere/cc")
    mpc._FALLBACK_LOGGED.clear()
    with caplog.at_level("WARNING", logger="uavedge.edge"):
        built = CompiledNmpc("rti", horizon=6, cache=tmp_path / "empty")
        CompiledNmpc("rti", horizon=6, cache=tmp_path / "empty")
    assert built.backend == SX and "no C compiler" in (built.fallback_reason or "")
    lines = [r for r in caplog.records if "mpc backend sx" in r.getMessage()]
    assert len(lines) == 1  # one log line, not one per build
    sol = built.controller().solve(np.array([*P_HOME, 0, 0, 0, 0, 0]), CRAZYFLIE.u_hover, horizon_refs(Hover(), 0, 6))
    assert sol.ok  # it still solves, on the SX path


def _hidden_compiler_env(tmp_path):
    """PATH without any C compiler (only this venv's bin folder), CC pointing nowhere, an empty cache."""
    bin_dir = Path(sys.executable).parent
    assert not any((bin_dir / cc).exists() for cc in ("cc", "gcc", "clang"))
    env = {k: v for k, v in os.environ.items() if k not in ("UAVEDGE_KEY", "CC")}
    env.update(PATH=str(bin_dir), CC="/nowhere/cc", UAVEDGE_CACHE_DIR=str(tmp_path / "empty-cache"))
    return env


async def _serve_stats(argv, env, timeout=60.0):
    proc = await asyncio.create_subprocess_exec(*argv, stderr=asyncio.subprocess.PIPE, env=env)
    lines = []
    try:
        while True:
            line = await asyncio.wait_for(proc.stderr.readline(), timeout)
            if not line:
                raise AssertionError("the edge exited before it was ready:\n" + "".join(lines))
            lines.append(line.decode())
            if b'"event": "ready"' in line:
                break
    finally:
        proc.send_signal(signal.SIGTERM)
    stats = await json_event(proc.stderr, "stats", timeout)
    await asyncio.wait_for(proc.wait(), timeout)
    return stats, "".join(lines)


async def test_serve_without_a_compiler_falls_back_and_says_so(tmp_path):
    """A fresh clone without a C compiler on PATH (and CC pointing nowhere) still serves, on the SX path, with
    one log line and ``"mpc_backend": "sx"`` in its stats."""
    key = write_key(tmp_path / "k.key")
    argv = [UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key), "--workers", "1"]
    stats, log = await _serve_stats([*argv, "--horizon", "10"], _hidden_compiler_env(tmp_path))
    assert stats["solver"] == "rti" and stats["mpc_backend"] == "sx"
    assert log.count("mpc backend sx") == 1 and "no C compiler" in log


@needs_cc
async def test_a_cache_built_elsewhere_serves_without_a_compiler(tmp_path):
    """What the edge image does: `uavedge edge build-cache` fills a folder (on a machine with a compiler); an edge
    with no compiler and that folder as its cache runs the compiled step."""
    cache = tmp_path / "shipped"
    r = subprocess.run(
        [
            UAVEDGE,
            "edge",
            "build-cache",
            "--dir",
            str(cache),
            "--horizon",
            "10",
            "--casadi-dir",
            str(codegen.casadi_dir()),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    lib, *entries = [json.loads(line) for line in r.stdout.splitlines()]
    assert lib["hpipm"] == "casadi" and lib["why_casadi"] is None
    assert [(e["horizon"], e["zones"], e["hpipm"]) for e in entries] == [(10, 0, "casadi"), (10, 1, "casadi")]
    env = _hidden_compiler_env(tmp_path)
    env["UAVEDGE_CACHE_DIR"] = str(cache)
    key = write_key(tmp_path / "k.key")
    argv = [UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key), "--workers", "1"]
    stats, log = await _serve_stats([*argv, "--horizon", "10"], env)
    assert stats["mpc_backend"] == "compiled" and stats["mpc_hpipm"] == "casadi" and "mpc backend sx" not in log


@needs_cc
@pytest.mark.skipif(shutil.which("patchelf") is None, reason="needs patchelf (pip install patchelf) on PATH")
async def test_a_cache_with_imported_libraries_serves_them_and_keeps_casadis_as_its_fallback(tmp_path):
    """`edge build-cache --hpipm SRC` imports the libraries and builds entries for them and for casadi's; an edge
    without a compiler serves on the imported ones, and on casadi's (still compiled) where they may not be used."""
    from tests.test_hpipm import _install

    cache = tmp_path / "shipped"
    src = _install(tmp_path / "inst")  # casadi's own pair, laid out as an install: BLASFEO's GENERIC target
    argv = [UAVEDGE, "edge", "build-cache", "--dir", str(cache), "--horizon", "10", "--hpipm", str(src)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lib, *entries = [json.loads(line) for line in r.stdout.splitlines()]
    assert lib["hpipm"] == "GENERIC"
    assert [(e["zones"], e["hpipm"]) for e in entries] == [(0, "GENERIC"), (1, "GENERIC"), (0, "casadi"), (1, "casadi")]
    env = _hidden_compiler_env(tmp_path)
    env["UAVEDGE_CACHE_DIR"] = str(cache)
    key = write_key(tmp_path / "k.key")
    serve = [UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key), "--workers", "1"]
    stats, log = await _serve_stats([*serve, "--horizon", "10"], env)
    assert stats["mpc_backend"] == "compiled" and stats["mpc_hpipm"] == "GENERIC", log
    stats, log = await _serve_stats([*serve, "--horizon", "10"], {**env, "UAVEDGE_HPIPM": "casadi"})
    assert stats["mpc_backend"] == "compiled" and stats["mpc_hpipm"] == "casadi", log
    assert "links casadi's HPIPM/BLASFEO, not the imported ones: UAVEDGE_HPIPM=casadi" in log
    bad = subprocess.run([*argv[:-1], str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--hpipm" in bad.stderr and "no such file" in bad.stderr


@needs_cc
async def test_serve_reports_the_compiled_backend_and_rti_sx(tmp_path):
    key = write_key(tmp_path / "k.key")
    argv = [UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key), "--workers", "1"]
    env = {k: v for k, v in os.environ.items() if k != "UAVEDGE_KEY"}
    stats, log = await _serve_stats([*argv, "--horizon", "10"], env)
    assert stats["solver"] == "rti" and stats["mpc_backend"] == "compiled" and "mpc backend sx" not in log
    stats, _ = await _serve_stats([*argv, "--horizon", "10", "--solver", "rti-sx"], env)
    assert stats["solver"] == "rti-sx" and stats["mpc_backend"] == "sx"


@needs_cc
def test_controllers_on_one_build_are_independent():
    """Each controller has its own CasADi memory, so its own HPIPM workspace and duals: two controllers flying
    different missions on one build, in two threads at once with no lock, give exactly what each gives alone."""
    build = CompiledNmpc("rti", horizon=10)
    missions = [by_name("circle"), by_name("figure8")]
    alone = [closed_loop(build.controller(), m, 4.0)["x"] for m in missions]
    together: list = [None, None]

    def fly(i):
        together[i] = closed_loop(build.controller(), missions[i], 4.0)["x"]

    threads = [threading.Thread(target=fly, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a, b)


def test_rti_sx_is_a_solver_everywhere(tmp_path):
    """`--solver rti-sx` (and the other names) are accepted by bench mpc, bench edge and edge serve, and the lab
    builds its sessions' NMPC from the name."""
    from edge_service.builds import controller_factory

    c = controller_factory("rti-sx", horizon=6)(0.05, 0)
    assert c.backend == SX and c.solver == "rti-sx"
    r = subprocess.run(
        [UAVEDGE, "bench", "mpc", "--solvers", "rti-sx,rti", "--horizon", "6", "--seconds", "7", "--json"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["solvers"]) == {"rti-sx", "rti"} and out["baseline"] == "rti-sx"
    assert out["solvers"]["rti-sx"]["backend"] == SX
    split = out["solvers"]["rti-sx"]["split_ms"]
    assert split["qp_data"]["median"] > 0 and split["qp_solve"]["median"] > 0
    assert "p99_ratio_vs_rti-sx" in out["solvers"]["rti"]
    for argv in (
        [UAVEDGE, "bench", "edge", "--solver", "nope"],
        [UAVEDGE, "edge", "serve", "--solver", "nope"],
        [UAVEDGE, "bench", "mpc", "--solvers", "rti-sx,nope"],
        [UAVEDGE, "scenario", "run", "paper-latency", "--virtual", "--solver", "nope"],
    ):
        bad = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "rti-sx" in bad.stderr, bad.stderr


@needs_cc
@pytest.mark.parametrize("zones, atol", [(0, 1e-6), (1, 1e-4)])
def test_a_parameter_every_stage_reads_flows_through(tmp_path, zones, atol):
    """The compiled step takes the OCP's parameters whatever they hold: here a 3-vector read by every stage's
    dynamics (an acceleration bias, as a disturbance estimate would be), appended to ``par`` after the per-stage
    zones. Its QP solution is CasADi's conic's on the same OCP (with zones to 1e-4 from this cold guess: the badly
    conditioned zone QP, see above), and the bias moves it."""
    import casadi as ca

    from edge_service.mpc import NA, _Ocp
    from uavedge.params import MPC_DT_S

    base = _Ocp(8, MPC_DT_S, DEFAULT_WEIGHTS, CRAZYFLIE, zones=zones)
    d = ca.SX.sym("d", 3)
    rows = []
    per = NA + zones
    for k in range(base.N):
        gk = base.g[k * per : (k + 1) * per]
        rows.append(ca.vertcat(gk[:3], gk[3:6] + MPC_DT_S * d, gk[6:]))
    ocp = type("Ocp", (), {})()
    for name in ("w", "cost", "is_gap", "lbg", "ubg", "lbw", "ubw", "ix", "iu", "N", "nu", "nw", "nz"):
        setattr(ocp, name, getattr(base, name))
    ocp.par, ocp.g = ca.vertcat(base.par, d), ca.vertcat(*rows)
    built = codegen.build_rti(ocp, tmp_path / "cache")
    call = mpc._CompiledCall(built.function)

    H, grad = ca.hessian(ocp.cost, ocp.w)
    g_lin = ca.substitute(grad - ca.mtimes(H, ocp.w), ocp.w, ca.DM.zeros(ocp.nw))
    A = ca.jacobian(ocp.g, ocp.w)
    qp_data = ca.Function("qp_data", [ocp.w, ocp.par], [H, g_lin, A, ca.mtimes(A, ocp.w) - ocp.g])
    opts = {
        "error_on_fail": False,
        "inf": 1e3,
        "hpipm": {"iter_max": 200, "res_g_max": 1e-10, "res_b_max": 1e-10, "res_d_max": 1e-10, "res_m_max": 1e-10},
    }
    conic = ca.conic("qp", "hpipm", {"h": H.sparsity(), "a": A.sparsity()}, opts)
    m = by_name("obstacles" if zones else "figure8")
    refs = horizon_refs(m, 6.0, ocp.N)
    xa0 = np.concatenate([m.reference(6.0).p, m.reference(6.0).v, [0, 0], CRAZYFLIE.u_hover])
    w = base.initial_guess(xa0, refs)
    solutions = []
    for bias in ((0.0, 0.0, 0.0), (0.3, -0.2, 0.1)):
        par = np.concatenate([base.params(refs), bias])
        Hn, gn, An, bn = qp_data(w, par)
        b = np.asarray(bn).ravel()
        lbw, ubw = base.bounds(xa0)
        want = np.asarray(
            conic(h=Hn, g=gn, a=An, lba=b, uba=np.where(ocp.is_gap, b, np.inf), lbx=lbw, ubx=ubw, x0=w)["x"]
        ).ravel()
        call.w[:], call.x0[:], call.par[:] = w, xa0, par
        call.cfg[:] = (1e-10, 200, 0, 0, 0)
        assert call() == 0 and call.info[0] == 0
        np.testing.assert_allclose(call.w_out, want, atol=atol, rtol=0)
        solutions.append(call.w_out.copy())
    assert np.abs(solutions[1] - solutions[0]).max() > 1e-3
