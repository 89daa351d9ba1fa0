"""The conventions every vehicle adapter shares, defined once: the thrust mapping (:func:`thrust_command` /
:func:`thrust_from_command`) and the thrust axis of Eq. 1 (:func:`thrust_axis`, evaluated from
:func:`uavedge.model.dynamics` itself). Sans-IO: plain functions."""

from __future__ import annotations

import numpy as np

from uavedge.arrays import Vec
from uavedge.model import dynamics
from uavedge.params import CRAZYFLIE, NX, VehicleParams


def thrust_command(thrust: float, hover: float, g: float = CRAZYFLIE.g) -> float:
    """Our mass-normalised thrust T (m/s^2, hover = g) -> the vehicle's thrust command, linear through the
    hover point: ``hover * T / g``. ``hover`` is the vehicle's command at hover: PX4's MPC_THR_HOVER (a
    normalised thrust in 0..1), ArduPilot's MOT_THST_HOVER (0..1), the Crazyflie's hover thrust (10001..60000).
    Linear is right for PX4 and ArduPilot (their normalised thrust is linearised by THR_MDL_FAC / MOT_THST_EXPO)
    and for a Crazyflie with battery compensation (the command is thrust, 65536 = 60 g). The caller clips to
    the vehicle's range."""
    return hover * thrust / g


def thrust_from_command(command: float, hover: float, g: float = CRAZYFLIE.g) -> float:
    """The inverse of :func:`thrust_command`."""
    return g * command / hover


def thrust_axis(phi: float, theta: float, p: VehicleParams = CRAZYFLIE) -> Vec:
    """The unit thrust direction of Eq. 1 in our frame (x east, y north, z up) for roll ``phi`` and pitch
    ``theta``: [cos(phi) sin(theta), -sin(phi), cos(phi) cos(theta)]. Evaluated from the model itself (the
    acceleration of unit thrust at rest, plus g), so the rotation is written once; its inverse is
    :func:`uavedge.model.tilt_for`."""
    x = np.zeros(NX)
    x[6], x[7] = phi, theta
    acc = np.asarray(dynamics(x, np.array([1.0, phi, theta]), p), dtype=float)[3:6]
    acc[2] += p.g
    return acc
