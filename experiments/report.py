"""Plots of a run, as the paper's figures (matplotlib, Agg backend, imported lazily).

- Fig. 3 ``fig3_xyz.png``: x, y, z against the reference, with the switching signal (onboard = 1).
- Fig. 4 ``fig4_top.png``: the top view (x-y), reference and flown path, onboard segments marked.
- Fig. 5 ``fig5_ec_lc.png``: e_c with l_c (Eq. 8).
- Fig. 6 ``fig6_ed_ld.png``: e_d with l_d (Eq. 9).
- Fig. 7 ``fig7_error.png``: raw e (Eq. 10), its sliding-window average and e_th.
- ``sinr.png``: the SINR the UAV saw against s_th.
- ``plan.png``: the plan's KPIs: plan deviation and plan remaining, against the plan policy's bounds.
- ``disturbance.png``: the edge's disturbance estimate (offset-free tracking): the acceleration bias per axis
  and the attitude reference offsets.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.summary import ONBOARD, Telemetry, read_telemetry
from uavedge import atomic
from uavedge.mission_file import load_mission
from uavedge.missions import KeepOut, from_spec
from uavedge.params import E_TH_M, S_TH_DB

PLOTS = (
    "fig3_xyz.png",
    "fig4_top.png",
    "fig5_ec_lc.png",
    "fig6_ed_ld.png",
    "fig7_error.png",
    "sinr.png",
    "plan.png",
    "disturbance.png",
)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _xy(tel: Telemetry, name: str, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, value) of the rows where ``name`` is known: the KPI columns are only filled on the ticks where a
    command arrived, and a line through NaN gaps would not be drawn at all."""
    t, y = tel["t"], tel[name]
    ok = np.isfinite(y) & np.isfinite(t)
    return t[ok], y[ok] * scale


def _onboard_spans(t: np.ndarray, mode: np.ndarray) -> list[tuple[float, float]]:
    spans, start = [], None
    for ti, m in zip(t, mode):
        if m == ONBOARD and start is None:
            start = ti
        elif m != ONBOARD and start is not None:
            spans.append((start, ti))
            start = None
    if start is not None and len(t):
        spans.append((start, t[-1]))
    return spans


def _shade(ax: Any, spans: list[tuple[float, float]]) -> None:
    for i, (a, b) in enumerate(spans):
        ax.axvspan(a, b, color="tab:red", alpha=0.12, lw=0, label="onboard" if i == 0 else None)


def _save(fig: Any, path: Path) -> None:
    """A PNG, atomically (:mod:`uavedge.atomic`): a plot is replaced whole or not at all."""
    with atomic.replace_file(path, binary=True) as fh:
        fig.savefig(fh, format="png", dpi=110)


def _title(meta: dict[str, Any], what: str) -> str:
    bits = [str(meta[k]) for k in ("profile", "policy") if meta.get(k)]
    return f"{what} ({', '.join(bits)})" if bits else what


def fig3_xyz(tel: Telemetry, path: Path, meta: dict[str, Any]) -> Path:
    plt = _plt()
    t, mode = tel["t"], tel["mode"]
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 8), gridspec_kw={"height_ratios": [3, 3, 3, 1]})
    spans = _onboard_spans(t, mode)
    for ax, c, rc in zip(axes, ("px", "py", "pz"), ("ref_x", "ref_y", "ref_z")):
        _shade(ax, spans)
        ax.plot(*_xy(tel, rc), "k--", lw=1, label="reference")
        ax.plot(*_xy(tel, c), "tab:blue", lw=1.2, label="actual")
        ax.set_ylabel(f"{c[1]} (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[3].step(t, (mode == ONBOARD).astype(float), "tab:red", where="post")
    axes[3].set_ylim(-0.1, 1.1)
    axes[3].set_yticks([0, 1], ["edge", "onboard"])
    axes[3].set_xlabel("t (s)")
    axes[0].set_title(_title(meta, "Fig. 3: trajectory in 3 axes and switching signal"))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def _zones(meta: dict[str, Any]) -> tuple[KeepOut, ...]:
    """The keep-out zones of the run's mission (from the spec its summary holds; an older summary's name), if any."""
    try:
        if meta.get("mission_spec"):
            return from_spec(meta["mission_spec"]).zones
        return load_mission(str(meta.get("mission") or "")).zones
    except ValueError:
        return ()


def fig4_top(tel: Telemetry, path: Path, meta: dict[str, Any]) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(tel["ref_x"], tel["ref_y"], "k--", lw=1, label="reference")
    ax.plot(tel["px"], tel["py"], "tab:blue", lw=1, label="actual")
    on = tel["mode"] == ONBOARD
    if on.any():
        ax.plot(tel["px"][on], tel["py"][on], ".", color="tab:red", ms=2, label="onboard")
    zones = _zones(meta)
    for i, z in enumerate(zones):
        ax.add_patch(
            plt.Circle(
                (z.x, z.y), z.radius, color="tab:orange", alpha=0.25, lw=0, label="keep-out zone" if i == 0 else None
            )
        )
        ax.add_patch(plt.Circle((z.x, z.y), z.radius, fill=False, color="tab:orange", lw=1))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(_title(meta, "Fig. 4: top view"))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def _err_lat(tel: Telemetry, path: Path, meta: dict[str, Any], e: str, lat: str, title: str) -> Path:
    plt = _plt()
    t = tel["t"]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(*_xy(tel, e), "tab:blue", lw=1, label=f"{e} (m)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{e} (m)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(*_xy(tel, lat, 1e3), "tab:orange", lw=1, alpha=0.8, label=f"{lat} (ms)")
    ax2.set_ylabel(f"{lat} (ms)", color="tab:orange")
    if lat == "l_d" and tel.has("l_loop"):  # the agent's e_d may use the loop age (uav fly --latency loop)
        ax2.plot(*_xy(tel, "l_loop", 1e3), color="tab:purple", lw=0.8, alpha=0.6, label="l_loop (ms)")
        ax2.legend(fontsize=8, loc="upper right")
    _shade(ax, _onboard_spans(t, tel["mode"]))
    ax.grid(alpha=0.3)
    ax.set_title(_title(meta, title))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def _threshold_plot(
    tel: Telemetry,
    path: Path,
    meta: dict[str, Any],
    series: list[tuple[str, str, float, str]],
    threshold: tuple[float, str],
    ylabel: str,
    title: str,
    height: float,
    legend_loc: str,
) -> Path:
    """Time series against a switching threshold, with the onboard spans shaded (Fig. 7, SINR)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, height))
    for name, style, lw, label in series:
        ax.plot(*_xy(tel, name), style, lw=lw, label=label)
    ax.axhline(threshold[0], color="tab:red", lw=1.2, label=threshold[1])
    _shade(ax, _onboard_spans(tel["t"], tel["mode"]))
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc=legend_loc)
    ax.set_title(_title(meta, title))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def fig7_error(tel: Telemetry, path: Path, meta: dict[str, Any]) -> Path:
    return _threshold_plot(
        tel,
        path,
        meta,
        [("e", "0.6", 0.8, "e (raw, Eq. 10)"), ("e_window", "k", 1.5, "e (sliding window)")],
        (E_TH_M, f"e_th = {E_TH_M} m"),
        "estimated error (m)",
        "Fig. 7: estimated error",
        4.0,
        "upper right",
    )


def sinr_plot(tel: Telemetry, path: Path, meta: dict[str, Any]) -> Path:
    return _threshold_plot(
        tel,
        path,
        meta,
        [("sinr_db", "tab:green", 1.2, "SINR (dB)")],
        (S_TH_DB, f"s_th = {S_TH_DB:g} dB"),
        "SINR (dB)",
        "SINR and s_th",
        3.5,
        "lower right",
    )


def plan_plot(tel: Telemetry, path: Path, meta: dict[str, Any]) -> Path:
    """Plan deviation (m) and plan remaining (s) over time, with the plan policy's default bounds."""
    from uav_agent.switch import PlanSwitch

    bounds = PlanSwitch()
    plt = _plt()
    t = tel["t"]
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(*_xy(tel, "plan_deviation"), "tab:blue", lw=1, label="plan deviation (m)")
    ax.axhline(bounds.bound, color="tab:blue", ls="--", lw=0.8, label=f"deviation bound {bounds.bound:g} m")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("plan deviation (m)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(*_xy(tel, "plan_remaining"), "tab:orange", lw=1, label="plan remaining (s)")
    ax2.axhline(bounds.margin, color="tab:orange", ls="--", lw=0.8, label=f"margin {bounds.margin:g} s")
    ax2.set_ylabel("plan remaining (s)", color="tab:orange")
    ax2.set_ylim(bottom=0)
    _shade(ax, _onboard_spans(t, tel["mode"]))
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8, loc="upper right")
    ax.set_title(_title(meta, "The plan's KPIs"))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def disturbance_plot(tel: Telemetry, path: Path, meta: dict[str, Any]) -> Path:
    """The edge's disturbance estimate d over time (the newest plan's): the acceleration bias d_x, d_y, d_z
    (m/s^2) above, the attitude reference offsets d_phi, d_theta (deg) below. Empty panels for a log without it
    (an edge with offset-free tracking off)."""
    plt = _plt()
    t = tel["t"]
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for name, color in (("d_x", "tab:blue"), ("d_y", "tab:orange"), ("d_z", "tab:green")):
        ax.plot(*_xy(tel, name), color=color, lw=1, label=name)
    for name, color in (("d_phi", "tab:purple"), ("d_theta", "tab:brown")):
        ax2.plot(*_xy(tel, name, 180 / np.pi), color=color, lw=1, label=name)
    ax.set_ylabel("acceleration bias (m/s²)")
    ax2.set_ylabel("attitude offset (deg)")
    ax2.set_xlabel("t (s)")
    for a in (ax, ax2):
        _shade(a, _onboard_spans(t, tel["mode"]))
        a.axhline(0.0, color="0.6", lw=0.6)
        a.legend(fontsize=8, loc="upper right", ncol=4)
    ax.set_title(_title(meta, "The edge's disturbance estimate"))
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def make_plots(tel: Telemetry, out_dir: str | Path, meta: dict[str, Any] | None = None) -> list[Path]:
    """Write every plot of :data:`PLOTS` into ``out_dir`` (created); returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = meta or {}
    tel = tel.select(tel["t"] >= 0.0)
    return [
        fig3_xyz(tel, out / PLOTS[0], meta),
        fig4_top(tel, out / PLOTS[1], meta),
        _err_lat(tel, out / PLOTS[2], meta, "e_c", "l_c", "Fig. 5: e_c with l_c (Eq. 8)"),
        _err_lat(tel, out / PLOTS[3], meta, "e_d", "l_d", "Fig. 6: e_d with l_d (Eq. 9)"),
        fig7_error(tel, out / PLOTS[4], meta),
        sinr_plot(tel, out / PLOTS[5], meta),
        plan_plot(tel, out / PLOTS[6], meta),
        disturbance_plot(tel, out / PLOTS[7], meta),
    ]


def report_run(run_dir: str | Path, on_read: Callable[[Path, Telemetry], object] | None = None) -> list[Path]:
    """Regenerate ``run_dir/plots/`` from ``run_dir/telemetry.csv``, else ``run_dir/telemetry.mcap`` (labels
    from summary.json if present). ``run_dir`` may also be a telemetry file (``uav fly --log F.csv|F.mcap``, cut
    short by a crash or not): its plots go to ``F-csv-plots/`` (``F-mcap-plots/``) beside it. ``on_read`` sees the
    telemetry read (its path and rows)."""
    import json

    run = Path(run_dir)
    if run.is_file() and run.suffix.lower() in (".csv", ".mcap"):
        tel_path, plots, summary = run, run.with_name(f"{run.stem}-{run.suffix[1:].lower()}-plots"), None
    else:
        tel_path = run / "telemetry.csv"
        if not tel_path.is_file() and (run / "telemetry.mcap").is_file():
            tel_path = run / "telemetry.mcap"
        if not tel_path.is_file():
            raise FileNotFoundError(
                f"{tel_path} not found: is {run} a run folder (from `uavedge scenario run`) or a .csv/.mcap log?"
            )
        plots, summary = run / "plots", run / "summary.json"
    meta: dict[str, Any] = {}
    if summary is not None and summary.is_file():
        try:
            meta = json.loads(summary.read_text())
        except ValueError:
            meta = {}
    tel = read_telemetry(tel_path)
    if on_read is not None:
        on_read(tel_path, tel)
    return make_plots(tel, plots, meta)


def describe_telemetry(path: Path, tel: Telemetry) -> str:
    """One line: the rows read, their mission-time span, and the rows dropped as cut."""
    t = tel["t"]
    span = f", t = {float(t[0]):.2f} .. {float(t[-1]):.2f} s" if len(t) else ""
    cut = f", {tel.dropped_rows} row(s) cut short dropped" if tel.dropped_rows else ""
    return f"telemetry {path}: {len(tel)} rows{span}{cut}"
