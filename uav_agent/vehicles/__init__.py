"""What flies: the simulator and the adapters to real vehicles, behind one interface.

* :mod:`~uav_agent.vehicles.interface`: ``VehicleIO``, what the agent core drives (sans-IO).
* :mod:`~uav_agent.vehicles.sim`: the simulated vehicle (Eq. 1, RK4 >= 200 Hz, wind, Vicon-like odometry).
* :mod:`~uav_agent.vehicles.conventions`: the thrust mapping and thrust axis every adapter shares.
* :mod:`~uav_agent.vehicles.mavlink`, :mod:`~uav_agent.vehicles.crazyflie`: sans-IO adapters (PX4 / ArduPilot
  over MAVLink, a Crazyflie through cflib).
* :mod:`~uav_agent.vehicles.drivers`: the ``--vehicle`` spec and the asyncio drivers that move bytes between a
  socket or radio and an adapter (the shell).
* :mod:`~uav_agent.vehicles.sim_autopilot`: the simulator behind a MAVLink endpoint (``uav sim-autopilot``).
"""
