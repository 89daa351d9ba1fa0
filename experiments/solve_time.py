"""Where the virtual-time lab's default solve time comes from: one committed ``uavedge bench mpc --json`` result.

The lab charges each solve a fixed virtual time (so runs are reproducible). That time is the default solver's
median in ``docs/lab/bench/mpc-circle.json`` (``uavedge bench mpc --mission circle --json``, committed with the
machine's load in it), read here and nowhere else; rerun the benchmark and commit its output to change it. Where
that file is not there (an installed package without the checkout's docs) or cannot be read, the default is
``"measured"`` (each solve's own CPU time), and :data:`SOURCE` says why.
"""

from __future__ import annotations

import json
from pathlib import Path

BENCH_FILE = Path(__file__).resolve().parent.parent / "docs" / "lab" / "bench" / "mpc-circle.json"
MEASURED = "measured"


def bench_solve_time(path: Path = BENCH_FILE) -> tuple[float | str, str]:
    """The default solver's median solve time (s) in a ``bench mpc --json`` result, and where it came from; or
    ``"measured"`` and why, if the file is absent or holds no such figure (a command never fails for it)."""
    try:
        result = json.loads(path.read_text())
        median_ms = float(result["solvers"][result["fast"]]["median_ms"])
    except FileNotFoundError:
        return MEASURED, f"{path} is not there: each solve's measured CPU time"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return MEASURED, f"{path} holds no median_ms of the default solver ({exc!r}): each solve's measured CPU time"
    return round(median_ms / 1e3, 9), f"the {result['fast']} solver's median in {path.name} (uavedge bench mpc --json)"


DEFAULT_SOLVE_S, SOURCE = bench_solve_time()
"""The lab's default solve time (seconds, or ``"measured"``), and a sentence saying where it comes from."""
