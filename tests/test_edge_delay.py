"""The whole sans-IO edge chain (session -> estimator -> MPC -> command) in virtual time, with uplink delay.

The UAV captures its state every 50 ms; the edge receives it ``L`` seconds later, delay-compensates it (Eq. 3-6),
solves Eq. 2 and the UAV applies the command at once. With compensation the circle is tracked better than when
the edge treats the delayed state as current.
"""

import numpy as np
import pytest

pytest.importorskip("casadi")

from edge_service.mpc import Nmpc
from edge_service.session import SessionTable, SolveJob
from uavedge.missions import Circle
from uavedge.model import integrate
from uavedge.params import CRAZYFLIE
from uavedge.wire import Message

DT = 0.05


def fly(delay_s: float, compensate: bool, seconds: float = 16.0, method: str = "model") -> float:
    mission = Circle()
    table = SessionTable(estimator_method=method)
    s = table.open(Message("hello", "u", 1, 1, 0.0, {"mission": mission.spec()}), None, 0.0)
    s.controller = Nmpc("rti")
    s.ready = True
    x = np.array([*mission.reference(0.0).p, 0, 0, 0, 0, 0], float)
    u = np.array(CRAZYFLIE.u_hover)
    t0 = 1000.0  # edge and UAV clocks agree (offset 0) in this test
    sent = []  # (arrival time, message)
    errs = []
    n_delay = round(delay_s / DT)
    for k in range(int(seconds / DT)):
        now = t0 + k * DT
        body = {"x": list(x), "t_capture": now, "t_mission": k * DT}
        if compensate:
            body["offset"] = 0.0
        sent.append((now + n_delay * DT, Message("state", "u", 1, k + 1, now, body)))
        while sent and sent[0][0] <= now + 1e-9:
            s.on_state(sent.pop(0)[1], "addr", now)
        job = s.tick(now)
        if isinstance(job, SolveJob):
            sol = job.run()
            s.command_body(job, sol, "ok", 1.0, now)
            if sol.ok:
                u = sol.u
        if k * DT >= mission.lead_in_s:
            errs.append(np.linalg.norm(x[:3] - mission.reference(k * DT).p))
        x = integrate(x, u, DT)
    return float(np.sqrt(np.mean(np.square(errs))))


@pytest.fixture(scope="module")
def rmse():
    """RMSE after the lead-in, 200 ms uplink delay, 12 s flights."""
    return {
        name: fly(0.2, comp, 12.0, method)
        for name, comp, method in (("model", True, "model"), ("taylor", True, "taylor"), ("none", False, "model"))
    }


def test_compensation_reduces_the_error_under_uplink_delay(rmse):
    # measured: 0.37 mm with compensation (as with no delay: model = plant), 6.4 mm without (200 ms uplink)
    assert rmse["model"] < 0.5 * rmse["none"]
    assert rmse["model"] < 0.03


def test_taylor_compensation_helps_less(rmse):
    """The paper's first-order Eq. 5-6 (measured: 5.0 mm) beats no compensation (6.4 mm) but not the model."""
    assert rmse["model"] < rmse["taylor"] < rmse["none"]
