"""Motion models of the odometry: constant-velocity prediction, deskewing, external guesses."""

from __future__ import annotations

from typing import Optional

import numpy as np

from rangereg_ros.core.geometry import invert, se3_exp, se3_log
from rangereg_ros.core.types import Transform


def scale_motion(delta: Transform, s: float) -> Transform:
    """``exp(s log(delta))``: the same constant-velocity motion over ``s`` times the interval."""
    if s == 1.0:
        return delta.copy()
    return se3_exp(s * se3_log(delta))


def deskew_points(points: np.ndarray, times: np.ndarray, delta: Transform,
                  dt: float) -> np.ndarray:
    """
    Express points measured at ``t0 + times`` in the sensor frame at the instant ``t0``.

    Under constant velocity the sensor moves by ``delta`` (T_previous_current) per ``dt``
    seconds, so ``T_t0_tau = exp((tau / dt) xi)`` with ``xi = log(delta)`` (the motion
    compensation of KISS-ICP, Vizzo et al. 2023, Sec. III-A). ``t0`` is any instant: the
    pipeline passes times relative to the sweep's middle (kiss-icp 1.x deskews to the last
    point, i.e. ``times - times.max()`` here, with ``delta`` the motion over the sweep's
    span). The closed form of the SE(3) exponential is evaluated
    per point: ``R = I + a K + b K^2``, ``t = s v + b K v + c K^2 v`` with
    ``a = sin(s theta) / theta``, ``b = (1 - cos(s theta)) / theta^2``,
    ``c = (s theta - sin(s theta)) / theta^3``.
    """
    xi = se3_log(delta)
    w, v = xi[:3], xi[3:]
    s = np.asarray(times, dtype=np.float64) / dt
    theta = float(np.linalg.norm(w))
    if theta < 1e-9:
        a, b, c = s, 0.5 * s**2, s**3 / 6.0
    else:
        st = s * theta
        a = np.sin(st) / theta
        b = (1.0 - np.cos(st)) / theta**2
        c = (st - np.sin(st)) / theta**3
    Kp = np.cross(w, points)
    K2p = np.cross(w, Kp)
    Kv = np.cross(w, v)
    K2v = np.cross(w, Kv)
    return (points + a[:, None] * Kp + b[:, None] * K2p + s[:, None] * v
            + b[:, None] * Kv + c[:, None] * K2v)


def guess_from_increment(T_odom_sensor_last: Transform, T_w_base_last: Transform,
                         T_w_base_now: Transform,
                         T_base_sensor: Optional[Transform] = None) -> Transform:
    """
    Predict the pose from an external odometry increment (e.g. wheel odometry).

    The base moved by ``inc = T_w_base_last^-1 T_w_base_now``; the sensor, rigidly mounted at
    ``T_base_sensor``, moved by ``T_base_sensor^-1 inc T_base_sensor``.
    """
    inc = invert(T_w_base_last) @ T_w_base_now
    if T_base_sensor is not None:
        inc = invert(T_base_sensor) @ inc @ T_base_sensor
    return T_odom_sensor_last @ inc
