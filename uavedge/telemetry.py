"""The telemetry contract, defined once: the modes, the switch reasons, the input sources and the columns of
the agent's log (one row per control tick). The agent's writers and the orchestration's readers (summaries,
plots, reports) both import it from here.

Cells: numbers as decimal text, text columns as their value, an empty cell for unknown (None, NaN, inf).
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Any

from uavedge.params import DISTURBANCE_NAMES


class Mode(StrEnum):
    """Who drives the low-level controller (the paper's switching signal, Fig. 3)."""

    EDGE = "edge"
    ONBOARD = "onboard"


class Reason(StrEnum):
    """Why a switch policy chose its mode at a tick (every decision carries one)."""

    NO_SESSION = "no_session"  # no command from any edge yet
    ENGAGED = "engaged"  # the first edge control of the flight
    OK = "ok"  # on the edge, every KPI good
    SINR = "sinr"  # SINR below its threshold (Sec. II-B.2)
    SINR_SILENT = "sinr_silent"  # the modem feed gave no SINR for its timeout
    ERROR = "error"  # estimated error above e_th (Eq. 8-10)
    DEADLINE = "deadline"  # no fresh command within the deadline
    TIMEOUT = "timeout"  # PX4-style offboard loss timeout
    LATENCY = "latency"  # loop latency above the RTT policy's threshold
    DWELL = "dwell"  # KPIs good, waiting out the return dwell
    RECOVERED = "recovered"  # back to the edge
    POLICY = "policy"  # a fixed-mode baseline (edge-only, onboard-only)
    PLAN_DEVIATION = "plan_deviation"  # the flight has left the edge's plan by more than the bound
    PLAN_EXHAUSTED = "plan_exhausted"  # less of the plan's horizon is left than the margin
    CONGESTION = "congestion"  # a run of stale commands: the uplink is congested (its commands answer old states)


class Source(StrEnum):
    """Where the applied input of a tick came from."""

    MPC = "mpc"  # a fresh edge command, over its own period
    PLAN = "plan"  # a later input of the newest command's plan (the MPC's horizon)
    PID = "pid"  # the onboard PID in onboard mode
    PID_FILL = "pid_fill"  # the hot-standby PID filling a gap in edge mode
    HOVER = "hover"  # edge-only with nothing to play: a level hover setpoint

    @property
    def onboard(self) -> bool:
        return self in (Source.PID, Source.PID_FILL)


# The contract's columns, in order; EXTRA_COLUMNS follow them in every log.
COLUMNS = (
    "t",
    "unix_t",
    "px",
    "py",
    "pz",
    "ref_x",
    "ref_y",
    "ref_z",
    "vx",
    "vy",
    "vz",
    "mode",
    "reason",
    "thrust",
    "roll",
    "pitch",
    "l_c",
    "l_d",
    "l_loop",
    "k",
    "e_c",
    "e_d",
    "e",
    "e_window",
    "sinr_db",
    "error_m",
    "target_x",
    "target_y",
    "target_z",
)
EXTRA_COLUMNS = (
    "u_source",
    "verdict",
    "cmd_seq",
    "e_short",
    "e_pending",
    "offset",
    "since_fresh",
    "plan_deviation",  # |p - the newest plan's prediction at now| (m)
    "plan_remaining",  # seconds of the newest plan's horizon left
    "edge",  # which edge drove the tick (its index in uav fly's --edge list); empty when onboard control drove
    *DISTURBANCE_NAMES,  # the newest plan's disturbance estimate (offset-free): d_x, d_y, d_z, d_phi, d_theta
)
ALL_COLUMNS = COLUMNS + EXTRA_COLUMNS
TEXT_COLUMNS = ("mode", "reason", "u_source", "verdict")


def format_cell(v: Any) -> str:
    """One cell: '' for unknown, 6 decimals for floats (3 beyond 1e6), ``str`` otherwise."""
    if v is None:
        return ""
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.6f}" if abs(v) < 1e6 else f"{v:.3f}"
    return str(v)


def parse_number(cell: str) -> float:
    """A numeric cell back to a float; '' and anything unparseable are NaN."""
    cell = cell.strip()
    if not cell:
        return math.nan
    try:
        return float(cell)
    except ValueError:
        return math.nan
