"""Every constant of the paper and of the vehicle, defined once.

Names follow the paper (Damigos, Seisa et al., "A Resilient Framework for 5G-Edge-Connected UAVs based on
Switching Edge-MPC and Onboard-PID Control"); equation numbers are the paper's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# ---------------------------------------------------------------------------------------------
# The paper's switch constants (Section II-B, Section III)
# ---------------------------------------------------------------------------------------------
E_TH_M = 0.15  # e_th: error threshold of the error switch, 0.15 m (Sec. III, Fig. 7)
S_TH_DB = 6.0  # s_th: SINR threshold of the SINR switch, 6 dB (Sec. III, Fig. 3)
WINDOW_SAMPLES = 50  # sliding window of the error estimate e, 50 samples (Sec. III)
P_HOME = (0.0, 4.0, 0.8)  # p_home = [0, 4, 0.8], the circle's centre (Fig. 4 caption)
FLAP_WINDOW_S = 1.0  # a return to the edge undone by a trip within this long is a flap (chatter)

# ---------------------------------------------------------------------------------------------
# Controller timing (Sec. II-A.1 and the LTU group's NMPC code for this model)
# ---------------------------------------------------------------------------------------------
MPC_DT_S = 0.05  # 20 Hz: f_exec of the paper's Eq. 9; the LTU NMPC runs at 20 Hz
MPC_HORIZON = 40  # N = 40 (LTU NMPC code for this model): a 2 s look-ahead

# Keep-out zones (missions' vertical cylinders), soft constraints of the edge's MPC with an exact penalty
KEEPOUT_MARGIN_M = 0.15  # the MPC keeps the UAV's centre this far outside a zone (its size and its tracking error)
KEEPOUT_RHO = 400.0  # exact (L1) penalty per m of violation per stage: above the constraint's multipliers
KEEPOUT_MU = 10.0  # a small quadratic on the slack, for the QP's conditioning


@dataclass(frozen=True)
class VehicleParams:
    """Eq. 1 parameters for a Crazyflie 2.x class vehicle.

    Sources: the LTU Robotics group's NMPC for this exact model (tau = 0.5 s, K = 1, A = (0.1, 0.1, 0.2)),
    and Bitcraze's Crazyflie 2.1 data (27 g with battery, about 60 gf total motor thrust).
    """

    g: float = 9.81  # m/s^2, standard gravity
    tau_phi: float = 0.5  # s, roll response time constant (LTU NMPC)
    tau_theta: float = 0.5  # s, pitch response time constant (LTU NMPC)
    k_phi: float = 1.0  # roll gain of the first-order attitude model (LTU NMPC)
    k_theta: float = 1.0  # pitch gain (LTU NMPC)
    a_x: float = 0.1  # 1/s, linear damping in x (LTU NMPC)
    a_y: float = 0.1  # 1/s, linear damping in y (LTU NMPC)
    a_z: float = 0.2  # 1/s, linear damping in z (LTU NMPC)
    # Mass-normalised thrust bounds. 60 gf of motor thrust on a ~30 g vehicle gives a thrust-to-weight
    # ratio near 2, so T_max = 1.9 g leaves headroom; T_min > 0 keeps the motors spinning (no free fall).
    t_min: float = 0.3 * 9.81  # m/s^2
    t_max: float = 1.9 * 9.81  # m/s^2
    # Roll/pitch reference bounds: the LTU code uses between pi/12 and pi/4; pi/12 (15 deg) is the
    # conservative end, ample for a 0.5 m/s circle (needs about 1.5 deg) and for 0.5 m recoveries.
    angle_max: float = math.pi / 12  # rad

    @property
    def u_min(self) -> tuple[float, float, float]:
        return (self.t_min, -self.angle_max, -self.angle_max)

    @property
    def u_max(self) -> tuple[float, float, float]:
        return (self.t_max, self.angle_max, self.angle_max)

    @property
    def u_hover(self) -> tuple[float, float, float]:
        """The input that holds a hover: T = g, level attitude."""
        return (self.g, 0.0, 0.0)


CRAZYFLIE = VehicleParams()

NX = 8  # x = [p(3), v(3), phi, theta]
NU = 3  # u = [T, phi_ref, theta_ref]
STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "phi", "theta")
INPUT_NAMES = ("thrust", "roll", "pitch")

# ---------------------------------------------------------------------------------------------
# Offset-free tracking: Eq. 1's disturbance d (uavedge.model.dynamics), estimated by the edge
# (edge_service.observer) and held constant through the MPC's horizon
# ---------------------------------------------------------------------------------------------
ND = 5  # d = [d_x, d_y, d_z (m/s^2, an acceleration bias), d_phi, d_theta (rad, offsets of the attitude references)]
DISTURBANCE_NAMES = ("d_x", "d_y", "d_z", "d_phi", "d_theta")
# Its bounds, from physics: an acceleration bias of at most 0.1 g per axis (a 7 m/s wind through the Crazyflie's
# drag; 38 % of the horizontal authority g tan(15 deg), so the MPC keeps most of its tilt for the mission), and
# attitude reference offsets of at most 0.1 rad (5.7 deg: a trim error of a few degrees, and on figure8, whose
# roll references reach the 15 deg limit, the offset that makes a 20 % slower loop fly as the model's, 0.05 rad).
D_ACCEL_MAX = 0.1 * 9.81  # m/s^2
D_ATTITUDE_MAX = 0.1  # rad


@dataclass(frozen=True)
class ObserverTuning:
    """The edge's disturbance observer (edge_service.observer): a Kalman filter on Eq. 1 augmented with d.

    Process noise intensities (per second): q_p, q_v on position and velocity (what Eq. 1 + d still misses),
    q_d on the acceleration bias and q_datt on the attitude reference offset (random walks: how fast they may
    change), q_att on the attitude. A gap of ``reset_after_s`` without a state (an outage) resets the observer:
    d = 0, the next state starts it again.
    """

    q_p: float = 1e-6  # m^2/s
    q_v: float = 1e-4  # (m/s)^2/s
    q_d: float = 0.05  # (m/s^2)^2/s
    q_att: float = 1e-7  # rad^2/s
    q_datt: float = 0.0025  # rad^2/s
    d_std0: float = 0.2  # m/s^2: the acceleration bias's prior (1 sigma) at a (re)start
    datt_std0: float = 0.05  # rad: the attitude reference offset's prior
    reset_after_s: float = 1.0


DEFAULT_OBSERVER = ObserverTuning()

# The Vicon-like odometry's noise (1 sigma): what the simulator adds and what the edge's observer assumes.
VICON_POS_STD, VICON_VEL_STD, VICON_ATT_STD = 0.002, 0.005, 0.0002  # m, m/s, rad


@dataclass(frozen=True)
class MpcWeights:
    """Eq. 2 weights (diagonals): Q_x (8x8), Q_u (3x3), Q_du (3x3).

    Values of the LTU NMPC for this model: position errors dominate, velocities are damped, attitude is
    kept small; the input cost pulls T to g and angles to level, and Q_du smooths the command.
    """

    q_x: tuple[float, ...] = (20.0, 20.0, 30.0, 3.0, 3.0, 4.0, 1.0, 1.0)
    q_u: tuple[float, ...] = (1.0, 10.0, 10.0)
    q_du: tuple[float, ...] = (2.0, 40.0, 40.0)


DEFAULT_WEIGHTS = MpcWeights()
