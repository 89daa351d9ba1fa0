"""bridge with a variant, flown in this process (the agent monkeypatched here, not in the code). Usage:
variant.py VARIANT SEEDS OUT.csv MISSION:PROFILE ...

VARIANT: ``base`` (as shipped); ``mX`` (the stale bound X s above the least loop age of the last 2 s, floor 0.15 s,
instead of 1.5x it, floor 0.25 s); ``riseR`` (no bridging of a plan whose command's loop age at arrival was more
than R s above that least age); ``nobridge`` (the PID fills every gap)."""

import csv
import sys
import time

import uav_agent.kpi as kpi
from experiments.config import run_config
from experiments.lab import run_virtual

variant, seeds, out, cells = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4:]
orig = kpi.KpiMonitor.bound
FLOOR, MARGIN = 0.15, 0.10
if variant.startswith("m"):
    MARGIN = float(variant[1:])


def bound(self, now):
    if not self.stale_cap:
        return self.stale_bound
    while self._ages and self._ages[0][0] < now - kpi.FOLLOW_WINDOW_S:
        self._ages.popleft()
    if not self._ages:
        return self.stale_bound
    return min(self.stale_cap, max(FLOOR, self._ages[0][1] + MARGIN))


if variant.startswith("m"):
    kpi.KpiMonitor.bound = bound
if variant.startswith("rise"):
    import uav_agent.agent as ag

    RISE = float(variant[4:])
    orig_b = ag.AgentCore._bridges

    def _bridges(self, c, view):
        k = self.peers[c.edge].kpi
        k.bound(view.now)  # prunes the window
        least = k._ages[0][1] if k._ages else None
        if least is not None and (c.t_arrival - c.t_capture) - least > RISE:
            return False
        return orig_b(self, c, view)

    ag.AgentCore._bridges = _bridges
if variant == "nobridge":
    import uav_agent.switch as sw

    sw.BridgeSwitch.bridges_gaps = False
rows = []
t0 = time.time()
for cell in cells:
    m, p = cell.split(":")
    for s in range(1, seeds + 1):
        r = run_virtual(run_config(p, policy="bridge", mission=m, seed=s, plots=False), write=False)
        tr = r["tracking"]
        rows.append(
            {
                "variant": variant,
                "mission": m,
                "profile": p,
                "seed": s,
                "rmse_m": tr["rmse_m"],
                "max_error_m": tr["max_error_m"],
                "switches": r["switches_to_onboard"],
                "flaps": r.get("flaps"),
            }
        )
with open(out, "w") as f:
    w = csv.DictWriter(f, list(rows[0]))
    w.writeheader()
    w.writerows(rows)
print(f"{len(rows)} runs in {time.time() - t0:.0f} s")
