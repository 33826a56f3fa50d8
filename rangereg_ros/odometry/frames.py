"""
Frames for a robot (REP 103 / 105): a static transform tree and the base-frame outputs.

No ROS here (the node's ``rangereg_ros.ros.tf_io`` feeds this from ``/tf_static``):

- :class:`TransformTree`: static transforms parent -> child as ``/tf_static`` carries them,
  chained on lookup (``base_link -> mount -> lidar``); a transform that would close a loop,
  holds NaN or inf, a non-unit quaternion (tf2's tolerance, ``|q|^2`` within 0.01 of 1) or
  an empty or equal frame pair is refused with a :class:`FrameError` naming the reason, and
  the tree stays as it was.
- :class:`BaseTracker`: turns the pipeline's sensor poses into what the node publishes for
  the base frame. Scans are registered in the sensor frame; with ``X = T_base_sensor``,
  odometry publishes ``T_odom_base = X T_odom_sensor X^-1`` (the odom frame is where the
  base started, as the sensor's odom frame is where the sensor started), localisation in a
  map publishes ``T_map_base = T_map_sensor X^-1`` and ``T_map_odom = T_map_base
  T_odom_base^-1``, with an odom frame that stays continuous when ``/initialpose`` moves the
  map pose. It also gives the twist in the base frame from the pose increment and the pose
  and twist covariances from the registration's.

Covariance conventions: the core's ``RegistrationResult.covariance`` is ``sigma^2 H^-1``
(``sigma^2`` the residual variance per degree of freedom, ``H`` the metric's normal
equations) of a left perturbation ``T <- exp(xi) T`` in the reference frame, ``xi = (rx, ry,
rz, tx, ty, tz)`` (rotation about the reference origin). ROS wants ``(x, y, z, rx, ry, rz)``
of the pose's position and of rotations about the header frame's axes (pose), and of the
body twist ``(vx, vy, vz, wx, wy, wz)`` in the child frame (twist).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from rangereg_ros.core.geometry import invert, make_transform, quat_to_matrix, se3_log, skew
from rangereg_ros.core.types import Transform

#: tf2's quaternion check: ``|q|^2`` must be within this of 1 (tf2 BufferCore).
QUATERNION_TOLERANCE = 0.01
#: Variance published for a twist that is not known yet (first scan, after a re-seed).
UNKNOWN_VARIANCE = 1e6


class FrameError(ValueError):
    """A transform or a frame that cannot be used; the message names the reason."""


def frame_name(name: str) -> str:
    """Return a frame id as tf2 keys it (no leading slash)."""
    return str(name).lstrip('/')


def rigid_transform(translation: Sequence[float], quaternion: Sequence[float],
                    what: str = 'transform') -> Transform:
    """
    Build a 4x4 from a translation and an ``(x, y, z, w)`` quaternion, strictly.

    Raises FrameError for NaN or inf, and for a quaternion whose squared norm is not within
    :data:`QUATERNION_TOLERANCE` of 1 (tf2 refuses those too); a nearly unit one is
    normalised.
    """
    t = np.asarray(translation, dtype=float).reshape(-1)
    q = np.asarray(quaternion, dtype=float).reshape(-1)
    if t.shape != (3,) or q.shape != (4,):
        raise FrameError(f'{what}: needs 3 translation and 4 quaternion values')
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise FrameError(f'{what}: NaN or inf in translation {t.tolist()} or rotation '
                         f'{q.tolist()}')
    n2 = float(q @ q)
    if abs(n2 - 1.0) >= QUATERNION_TOLERANCE:
        raise FrameError(f'{what}: quaternion {q.tolist()} is not unit (|q| = '
                         f'{np.sqrt(n2):.6g})')
    return make_transform(quat_to_matrix(q / np.sqrt(n2))[0], t)


class TransformTree:
    """
    Static transforms as a tree of frames; ``lookup(target, source)`` is ``T_target_source``.

    Each child has one parent (the latest transform naming it as child wins, as in tf2).
    """

    def __init__(self) -> None:
        self._parent: Dict[str, Tuple[str, Transform]] = {}   # child -> (parent, T_parent_child)
        self.version = 0        # bumped at every accepted change

    def __len__(self) -> int:
        return len(self._parent)

    def frames(self) -> List[str]:
        """Every frame named by an accepted transform."""
        names = set(self._parent)
        names.update(p for p, _ in self._parent.values())
        return sorted(names)

    def set_transform(self, parent: str, child: str, translation: Sequence[float],
                      quaternion: Sequence[float]) -> None:
        """Add or replace ``parent -> child``; FrameError (tree unchanged) when unusable."""
        parent, child = frame_name(parent), frame_name(child)
        if not parent or not child:
            raise FrameError(f'transform {parent!r} -> {child!r}: empty frame id')
        if parent == child:
            raise FrameError(f'transform {parent!r} -> {child!r}: a frame cannot be its own '
                             f'parent')
        T = rigid_transform(translation, quaternion, f'transform {parent} -> {child}')
        # a loop: the new parent already hangs below the child
        chain = [parent]
        frame = parent
        while frame in self._parent and len(chain) <= len(self._parent) + 1:
            frame = self._parent[frame][0]
            chain.append(frame)
            if frame == child:
                raise FrameError(f'transform {parent} -> {child} would close a loop '
                                 f'({" -> ".join(reversed(chain))} -> {parent})')
        self._parent[child] = (parent, T)
        self.version += 1

    def _to_root(self, frame: str) -> Tuple[str, Transform]:
        """Return ``(root, T_root_frame)``."""
        T = np.eye(4)
        for _ in range(len(self._parent) + 1):
            if frame not in self._parent:
                return frame, T
            parent, T_pc = self._parent[frame]
            T = T_pc @ T
            frame = parent
        raise FrameError('transform tree has a loop')   # set_transform never lets one in

    def lookup(self, target: str, source: str) -> Optional[Transform]:
        """Return ``T_target_source`` (the pose of ``source`` in ``target``), None if unknown."""
        target, source = frame_name(target), frame_name(source)
        if target == source:
            return np.eye(4)
        known = set(self.frames())
        if target not in known or source not in known:
            return None
        root_t, T_rt = self._to_root(target)
        root_s, T_rs = self._to_root(source)
        if root_t != root_s:
            return None
        return invert(T_rt) @ T_rs

    def explain(self, target: str, source: str) -> str:
        """Say why ``lookup(target, source)`` is None ('' when it is not)."""
        target, source = frame_name(target), frame_name(source)
        known = set(self.frames())
        missing = [f for f in (target, source) if f not in known and target != source]
        if missing:
            return (f'no static transform names {" or ".join(repr(f) for f in missing)} '
                    f'(known frames: {", ".join(sorted(known)) or "none"})')
        if self.lookup(target, source) is None:
            return (f'{target!r} (tree of {self._to_root(target)[0]!r}) and {source!r} '
                    f'(tree of {self._to_root(source)[0]!r}) are not connected')
        return ''


# --------------------------------------------------------------------------- covariances
def adjoint(T: Transform) -> np.ndarray:
    """6x6 adjoint of ``T`` for twists ``(omega, v)``: ``T exp(xi) T^-1 = exp(Ad_T xi)``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


_ROS_ORDER = [3, 4, 5, 0, 1, 2]     # (omega, v) -> (v, omega), i.e. x y z rx ry rz


def floor_variances(C: np.ndarray, floor: float) -> np.ndarray:
    """Raise every diagonal entry to at least ``floor`` (stays positive semi-definite)."""
    C = 0.5 * (C + C.T)
    d = np.diag(C)
    return C + np.diag(np.maximum(floor - d, 0.0))


def pose_covariance(C_left: np.ndarray, T: Transform, floor: float) -> np.ndarray:
    """
    ROS pose covariance (x y z rx ry rz) of ``T`` from a left-perturbation one ``(omega, v)``.

    ``exp(xi) T`` moves the position by ``v + omega x p``; rotations stay about the header
    frame's axes. Non-finite input gives :data:`UNKNOWN_VARIANCE` on the diagonal.
    """
    if C_left is None or not np.isfinite(C_left).all():
        return np.diag([UNKNOWN_VARIANCE] * 6)
    J = np.eye(6)
    J[3:, :3] = -skew(T[:3, 3])
    C = J @ C_left @ J.T
    return floor_variances(C[np.ix_(_ROS_ORDER, _ROS_ORDER)], floor)


def twist_covariance(C_left: np.ndarray, T: Transform, dt: float, floor: float) -> np.ndarray:
    """
    ROS twist covariance (vx vy vz wx wy wz) in the child frame of a pose increment over ``dt``.

    The previous pose is taken as exact (the scan is registered to a map built from it), so
    the increment's body-frame uncertainty is the current pose's, ``Ad_{T^-1} C Ad^T``, and
    the velocity's is that over ``dt^2``.
    """
    if C_left is None or not np.isfinite(C_left).all() or dt <= 0:
        return np.diag([UNKNOWN_VARIANCE] * 6)
    A = adjoint(invert(T))
    C = A @ C_left @ A.T / (dt * dt)
    return floor_variances(C[np.ix_(_ROS_ORDER, _ROS_ORDER)], floor / (dt * dt))


def body_twist(T_prev: Transform, T_cur: Transform, dt: float) -> np.ndarray:
    """Return the constant body twist ``(v, omega)`` taking ``T_prev`` to ``T_cur`` in ``dt``."""
    xi = se3_log(invert(T_prev) @ T_cur) / dt
    return np.concatenate([xi[3:], xi[:3]])


# --------------------------------------------------------------------------- base outputs
@dataclass
class BasePoses:
    """What one scan gives for the base frame (all 4x4 ``T_parent_child``)."""

    stamp_s: float
    T_odom_base: Transform
    T_map_base: Optional[Transform]     # localisation only
    T_map_odom: Optional[Transform]     # localisation only
    twist: Optional[np.ndarray]         # (vx vy vz wx wy wz) in the base frame; None: unknown
    pose_covariance: np.ndarray         # 6x6, ROS order, of T_odom_base
    twist_covariance: np.ndarray        # 6x6, ROS order
    T_out_ref: Transform                # points in the pipeline's frame -> the output frame


class BaseTracker:
    """
    The base frame's poses, twist and covariances from the pipeline's sensor poses.

    Parameters
    ----------
    localization : bool
        True with ``reference: model``: the pipeline's frame is the map; the tracker keeps
        an odom frame (the map frame until the first re-seed) whose ``map -> odom`` absorbs
        every re-seed, so ``odom -> base`` never jumps.
    min_variance : float
        Floor of every published pose variance [m^2, rad^2] (the twist's is over ``dt^2``).

    """

    def __init__(self, localization: bool = False, min_variance: float = 1e-6) -> None:
        self.localization = localization
        self.min_variance = float(min_variance)
        self.reset()

    def reset(self) -> None:
        """Forget the trajectory (tracking restarted)."""
        self._T_map_odom = np.eye(4)
        self._last: Optional[Tuple[float, Transform, Transform]] = None  # stamp, odom, map
        self._reseeded = False

    def reseed(self) -> None:
        """Mark that the next map pose was re-seeded: odom continues, ``map -> odom`` jumps."""
        self._reseeded = True

    def update(self, stamp_s: float, T_ref_sensor: Transform, X: Transform,
               C_left: Optional[np.ndarray] = None) -> BasePoses:
        """
        Compute the base outputs of a scan.

        ``T_ref_sensor`` is the pipeline's pose (odom of the sensor, or map), ``X`` is
        ``T_base_sensor`` and ``C_left`` the registration covariance of ``T_ref_sensor``
        (left perturbation in the pipeline's frame; None when there was no registration).
        """
        X_inv = invert(X)
        if self.localization:
            T_map_base = T_ref_sensor @ X_inv
            if self._reseeded and self._last is not None:
                # odom stays where it was; map -> odom takes the jump
                self._T_map_odom = T_map_base @ invert(self._last[1])
            A = invert(self._T_map_odom)          # pipeline frame (map) -> odom
            T_odom_base = A @ T_map_base
            T_out_ref = np.eye(4)
        else:
            T_map_base = None
            T_odom_base = X @ T_ref_sensor @ X_inv
            A = X
            T_out_ref = X
        if C_left is None:
            C_odom = None
        else:
            Ad = adjoint(A)
            C_odom = Ad @ C_left @ Ad.T
        twist, C_twist = None, np.diag([UNKNOWN_VARIANCE] * 6)
        if self._last is not None and not self._reseeded and stamp_s > self._last[0]:
            dt = stamp_s - self._last[0]
            twist = body_twist(self._last[1], T_odom_base, dt)
            C_twist = twist_covariance(C_odom, T_odom_base, dt, self.min_variance)
        C_pose = (pose_covariance(C_odom, T_odom_base, self.min_variance) if C_odom is not None
                  else np.diag([self.min_variance] * 6))
        self._reseeded = False
        self._last = (float(stamp_s), T_odom_base, T_map_base)
        return BasePoses(
            stamp_s=float(stamp_s), T_odom_base=T_odom_base, T_map_base=T_map_base,
            T_map_odom=self._T_map_odom.copy() if self.localization else None, twist=twist,
            pose_covariance=C_pose, twist_covariance=C_twist, T_out_ref=T_out_ref)


def registration_covariance(result, reference: str) -> Optional[np.ndarray]:
    """
    Left-perturbation covariance of a :class:`ScanResult`'s pose in the pipeline's frame.

    ``reference: previous`` registers against the previous scan, whose frame is the
    previous pose: ``exp(xi) T_inc`` seen in the odom frame is ``Ad_{T_prev} xi``.
    """
    reg = getattr(result, 'registration', None)
    if reg is None or getattr(reg, 'covariance', None) is None:
        return None
    C = np.asarray(reg.covariance, dtype=float)
    if C.shape != (6, 6):
        return None
    if reference == 'previous':
        A = adjoint(result.T_odom_sensor @ invert(reg.T_target_source))
        C = A @ C @ A.T
    return C


def check_frames(odom_frame: str, base_frame: str, map_frame: str,
                 localization: bool) -> None:
    """Raise FrameError when the frame parameters cannot form a tree."""
    odom, base, map_ = frame_name(odom_frame), frame_name(base_frame), frame_name(map_frame)
    if not odom:
        raise FrameError('odom_frame is empty')
    if base and base == odom:
        raise FrameError(f'base_frame and odom_frame are both {odom!r}')
    if localization:
        if not map_:
            raise FrameError('map_frame is empty (reference: model publishes map -> odom)')
        if map_ in (odom, base):
            raise FrameError(f'map_frame {map_!r} must differ from odom_frame and base_frame')
