"""uav_agent: the onboard half of the paper (Sections II-A.3 and II-B) as a UAV agent service.

Modules (sans-IO cores, thin asyncio shell):

* :mod:`uav_agent.vehicles.sim`: ``Vehicle`` (Eq. 1, RK4 >= 200 Hz, saturation, wind), ``Odometry`` (Vicon-like).
* :mod:`uav_agent.vehicles.interface`: ``VehicleIO``, what the core drives (the simulator or a real vehicle's adapter).
* :mod:`uav_agent.pid`: ``PositionPid`` (Eq. 7, anti-windup, derivative on measurement, feed-forward).
* :mod:`uav_agent.fallback`: ``Fallback`` (continue | home | hold).
* :mod:`uav_agent.kpi`: ``KpiMonitor`` (Eq. 8-10: k, l_c, l_d, loop age, e_c, e_d, e, 50-sample window).
* :mod:`uav_agent.sinr`: ``SinrMonitor`` (modem feed, gaps, silent timeout).
* :mod:`uav_agent.plan`: ``Plan``, ``PlanTracker`` (the edge's plan onboard: plan deviation, plan remaining).
* :mod:`uav_agent.switch`: policies ``plan`` (default), ``resilient``, ``paper``, ``timeout``, ``rtt``,
  ``edge-only``, ``onboard-only``: ``update(now, KpiView) -> Decision(mode, reason)``.
* :mod:`uav_agent.peers`: ``EdgePeer``, one edge's session, epoch, anti-replay, KPIs and clock offset.
* :mod:`uav_agent.agent`: ``AgentCore`` ties them together (``on_datagram``, ``on_sinr``, ``step``), for one or
  more redundant edges.
* :mod:`uav_agent.client`: the asyncio UDP shell (``run_agent``: a socket per edge, rebinding a silent one);
  :mod:`uav_agent.cli`: ``uavedge uav fly`` and ``uavedge uav sim-autopilot``.
* :mod:`uav_agent.vehicles`: what flies: the simulator, the adapters to real vehicles (``uav fly --vehicle
  mavlink:...`` / ``crazyflie:...``), their drivers, and the simulator behind a MAVLink endpoint.
* :mod:`uav_agent.telemetry`, :mod:`uav_agent.mcap_log`: the CSV and MCAP logs.

The virtual-time lab that drives ``AgentCore`` against the real edge core is :mod:`experiments.lab`.
Never imports CasADi nor ``edge_service``.
"""
