"""Where the virtual-time lab's default solve time comes from: one committed ``uavedge bench mpc --json`` result.

The lab charges each solve a fixed virtual time (so runs are reproducible). That time is the default solver's
median in ``docs/lab/bench/mpc-circle.json`` (``uavedge bench mpc --mission circle --json``, committed with the
machine's load in it), read here and nowhere else; rerun the benchmark and commit its output to change it. Where
that file is not there (an installed package without the checkout's docs), the default is ``"measured"``: each
solve's own CPU time.
"""

from __future__ import annotations

import json
from pathlib import Path

BENCH_FILE = Path(__file__).resolve().parent.parent / "docs" / "lab" / "bench" / "mpc-circle.json"
MEASURED = "measured"


def bench_solve_time(path: Path = BENCH_FILE) -> float | str:
    """The default solver's median solve time (s) in a ``bench mpc --json`` result, or ``"measured"`` if the file
    is absent. A file without that figure is an error (it names the file), never a silent default."""
    try:
        result = json.loads(path.read_text())
    except FileNotFoundError:
        return MEASURED
    try:
        return float(result["solvers"][result["fast"]]["median_ms"]) / 1e3
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(
            f"{path}: no median_ms of the default solver ({exc!r}); rerun `uavedge bench mpc --json`"
        ) from exc


DEFAULT_SOLVE_S: float | str = bench_solve_time()
"""The lab's default solve time: seconds (from :data:`BENCH_FILE`), or ``"measured"``."""
