"""Issue 23: a command's plan is applied at the times the edge solved it for, not from its arrival, so a slower
loop (a slower machine: longer solves, slower hops) costs a little accuracy and no growing lag. The lag behind
the reference is the summary's own metric (experiments.summary.lag_metrics)."""

import numpy as np
import pytest

from experiments.summary import Telemetry, lag_metrics, reference_lag
from uavedge.missions import Circle, Figure8, Hover


# -- the lag metric ------------------------------------------------------------------------------------------
def _telemetry(mission, lag_of_t, duration=60.0, dt=0.02):
    t = np.arange(0.0, duration, dt)
    pos = mission.positions(t - lag_of_t(t))
    return Telemetry({"t": t, "px": pos[:, 0], "py": pos[:, 1], "pz": pos[:, 2]})


@pytest.mark.parametrize("mission", [Figure8(), Circle()])
def test_reference_lag_recovers_a_known_shift(mission):
    t = np.arange(10.0, 20.0, 0.02)
    assert reference_lag(t, mission.positions(t - 0.04), mission) == pytest.approx(0.04, abs=1e-4)
    assert reference_lag(t, mission.positions(t + 0.02), mission) == pytest.approx(-0.02, abs=1e-4)
    assert reference_lag(t, Hover().positions(t), Hover()) is None  # a reference that does not move: no timing


def test_lag_growth_is_end_minus_start():
    m = Figure8()
    steady = lag_metrics(_telemetry(m, lambda t: 0.025 + 0 * t), m)
    assert steady["lag_start_ms"] == pytest.approx(25.0, abs=0.1)
    assert steady["lag_growth_ms"] == pytest.approx(0.0, abs=0.1)
    growing = lag_metrics(_telemetry(m, lambda t: 0.02 + 0.001 * t), m)  # 1 ms more every second
    # the windows' middles are 11 s (after the 6 s lead-in) and 55 s
    assert growing["lag_growth_ms"] == pytest.approx(44.0, abs=1.0)
    short = lag_metrics(_telemetry(m, lambda t: 0.02 + 0 * t, duration=20.0), m)
    assert short["lag_growth_ms"] is None  # no room for two windows after the lead-in
