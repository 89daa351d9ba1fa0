"""uav_agent: the onboard half of the paper (Sections II-A.3 and II-B) as a UAV agent service.

Modules (sans-IO cores, thin asyncio shell):

* :mod:`uav_agent.sim`: ``Vehicle`` (Eq. 1, RK4 >= 200 Hz, saturation, wind), ``Odometry`` (Vicon-like).
* :mod:`uav_agent.pid`: ``PositionPid`` (Eq. 7, anti-windup, derivative on measurement, feed-forward).
* :mod:`uav_agent.planner`: ``FallbackPlanner`` (continue | home | hold).
* :mod:`uav_agent.kpi`: ``KpiMonitor`` (Eq. 8-10: k, l_c, l_d, loop age, e_c, e_d, e, 50-sample window).
* :mod:`uav_agent.sinr`: ``SinrMonitor`` (modem feed, gaps, silent timeout).
* :mod:`uav_agent.switch`: policies ``paper``, ``resilient``, ``timeout``, ``rtt``, ``edge-only``,
  ``onboard-only``: ``update(now, KpiView) -> Decision(mode, reason)``.
* :mod:`uav_agent.agent`: ``AgentCore`` ties them together (``on_datagram``, ``on_sinr``, ``step``).
* :mod:`uav_agent.harness`: virtual-time runs (``simulate``) with a PD ``FakeEdge`` and a link model.
* :mod:`uav_agent.client`: the asyncio UDP shell (``run_agent``); :mod:`uav_agent.cli`: ``uavedge uav fly``.
* :mod:`uav_agent.telemetry`: the CSV log.

Never imports CasADi nor ``edge_service``.
"""
