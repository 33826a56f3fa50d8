"""
Ray-casting range-sensor simulator over analytic scenes (no ROS).

A scene is a set of analytic primitives in a *site* frame (z up, ground at z = 0): infinite
planes, oriented boxes (yaw about z) and vertical finite cylinders with caps. A sensor model
gives the beam pattern (spinning multi-beam LiDAR or a 2D laser scanner); a
:class:`SensorMotion` gives the continuous sensor pose. Every ray is intersected exactly with
every nearby primitive (slab test for boxes, Kay and Kajiya 1986; quadratic for cylinders),
so each simulated return lies on the analytic surface up to the simulated range noise, which
:meth:`Scene.surface_distance` lets a test check.

Realism that odometry needs: the beam elevations are jittered by
up to +-0.3 deg and the azimuth grid gets a random phase in every scan, as real sensors do;
ranges get Gaussian noise; returns at grazing incidence and a small random fraction drop out.
With ``sweep=True`` every azimuth column is fired from the pose at its own time within the
scan period (the sensor moves during the sweep) and each point carries its time relative to the
scan stamp. By default a spinning sensor's stamp is the middle of its sweep (a 2D scanner's
its first beam, as LaserScan times are); ``sweep_stamp`` puts it at the sweep's start, middle
or end instead (drivers differ), with the sweep itself, and so every point, unchanged. The
ground truth is the pose at the stamp (:meth:`Simulator.pose_at` gives it at any instant).

Frames follow REP 103: x forward, y left, z up. Ground-truth poses ``T_world_sensor`` are given
in a *world* frame that coincides with the first scan's sensor frame (the odometry frame; for a
swept spinning sensor its frame at the middle of the first sweep, wherever ``sweep_stamp``
puts the stamp), so an odometry estimate can be compared with them without alignment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from rangereg_ros.core.geometry import invert

_EPS = 1e-6
_CHUNK = 2048


# --------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------

def _nearest_hits(t: np.ndarray, best: np.ndarray
                  ) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """
    Return the rays whose nearest primitive beats the best hit so far.

    ``t`` (N, M) holds the hit distance of each ray with each of M candidates (inf: none).
    Returns (rays, candidate index, distance) of the rays that hit something nearer than
    ``best`` (N,), or None when no ray does.
    """
    j = np.argmin(t, axis=1)
    rows = np.arange(t.shape[0])
    tj = t[rows, j]
    hit = tj < best
    if not hit.any():
        return None
    return rows[hit], j[hit], tj[hit]


@dataclass
class Scene:
    """
    Analytic primitives in the site frame (z up, metres).

    planes: ``normals`` (P, 3) unit and ``offsets`` (P,), the surface ``n . x = c``.
    boxes: ``centers`` (B, 3), ``half_sizes`` (B, 3), ``yaws`` (B,) rad about z.
    cylinders: vertical, ``cyl_xy`` (C, 2) axis position, ``cyl_radius`` (C,), ``cyl_z`` (C, 2)
    bottom and top heights. ``*_refl`` are reflectivities in [0, 1] used for intensity.
    """

    name: str
    plane_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    plane_offsets: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plane_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_centers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    box_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cyl_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_z: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cyl_refl: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def num_primitives(self) -> int:
        return len(self.plane_offsets) + len(self.box_yaw) + len(self.cyl_radius)

    # ---- ray casting ---------------------------------------------------------------------

    def raycast(self, origins: np.ndarray, directions: np.ndarray, max_range: float
                ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Nearest intersection of each ray with the scene.

        Parameters
        ----------
        origins : (N, 3) array
            Ray origins in the site frame.
        directions : (N, 3) array
            Unit ray directions in the site frame.
        max_range : float
            Rays are only traced up to this distance (m).

        Returns
        -------
        ranges : (N,) distance to the first hit, ``inf`` when nothing is hit within range.
        normals : (N, 3) unit surface normals at the hits (zero where no hit).
        reflectivity : (N,) reflectivity of the surface hit (zero where no hit).

        """
        origins = np.broadcast_to(np.asarray(origins, dtype=float), directions.shape)
        n = directions.shape[0]
        best = np.full(n, np.inf)
        normals = np.zeros((n, 3))
        refl = np.zeros(n)
        self._cast_planes(origins, directions, best, normals, refl)
        lo = origins.min(axis=0) - max_range
        hi = origins.max(axis=0) + max_range
        box_idx = self._cull(self.box_centers, np.linalg.norm(self.box_half, axis=1), lo, hi)
        cyl_c = np.column_stack([self.cyl_xy, self.cyl_z.mean(axis=1)]) if len(
            self.cyl_radius) else np.zeros((0, 3))
        cyl_idx = self._cull(cyl_c, self.cyl_radius + 0.5 * np.ptp(self.cyl_z, axis=1)
                             if len(self.cyl_radius) else np.zeros(0), lo, hi)
        box_r = np.linalg.norm(self.box_half[:, :2], axis=1)
        for s in range(0, n, _CHUNK):
            sl = slice(s, min(n, s + _CHUNK))
            o, d = origins[sl], directions[sl]
            bi = self._sector(o, d, self.box_centers[box_idx, :2], box_r[box_idx], box_idx)
            ci = self._sector(o, d, self.cyl_xy[cyl_idx], self.cyl_radius[cyl_idx], cyl_idx)
            if bi.size:
                self._cast_boxes(o, d, bi, best[sl], normals[sl], refl[sl])
            if ci.size:
                self._cast_cylinders(o, d, ci, best[sl], normals[sl], refl[sl])
        miss = best > max_range
        best[miss] = np.inf
        normals[miss] = 0.0
        refl[miss] = 0.0
        return best, normals, refl

    @staticmethod
    def _cull(centers, radii, lo, hi) -> np.ndarray:
        if len(radii) == 0:
            return np.zeros(0, dtype=int)
        keep = np.all((centers + radii[:, None] >= lo) & (centers - radii[:, None] <= hi), axis=1)
        return np.flatnonzero(keep)

    @staticmethod
    def _sector(o, d, centers_xy, radii, idx) -> np.ndarray:
        """Primitives whose bounding circle meets the azimuth sector spanned by the rays."""
        if idx.size == 0:
            return idx
        dxy = d[:, :2]
        norm = np.hypot(dxy[:, 0], dxy[:, 1])
        if norm.min() < 1e-3:
            return idx
        mean = dxy.sum(axis=0)
        if np.hypot(*mean) < 0.5 * d.shape[0]:
            return idx                                   # sector wider than ~120 deg
        mean_az = np.arctan2(mean[1], mean[0])
        half = np.abs(np.angle(np.exp(1j * (np.arctan2(dxy[:, 1], dxy[:, 0]) - mean_az)))).max()
        o0 = o[:, :2].mean(axis=0)
        spread = np.hypot(*(o[:, :2] - o0).T).max()
        rel = centers_xy - o0
        dist = np.hypot(rel[:, 0], rel[:, 1])
        r = radii + spread
        with np.errstate(invalid='ignore'):
            ang_r = np.where(dist > r, np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0, 1)),
                             np.pi)
        diff = np.abs(np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - mean_az))))
        return idx[diff <= half + ang_r + 1e-3]

    def _cast_planes(self, o, d, best, normals, refl) -> None:
        for nrm, c, r in zip(self.plane_normals, self.plane_offsets, self.plane_refl):
            denom = d @ nrm
            with np.errstate(divide='ignore', invalid='ignore'):
                t = (c - o @ nrm) / denom
            hit = (np.abs(denom) > 1e-12) & (t > _EPS) & (t < best)
            best[hit] = t[hit]
            normals[hit] = nrm
            refl[hit] = r

    def _cast_boxes(self, o, d, idx, best, normals, refl) -> None:
        c = self.box_centers[idx]
        h = self.box_half[idx]
        cy, sy = np.cos(self.box_yaw[idx]), np.sin(self.box_yaw[idx])
        # Rays into each box's frame: q = R_z(-yaw) (p - c); shapes (N, M).
        px = o[:, 0:1] - c[:, 0]
        py = o[:, 1:2] - c[:, 1]
        ol = np.stack([cy * px + sy * py, -sy * px + cy * py, o[:, 2:3] - c[:, 2]], axis=-1)
        dl = np.stack([cy * d[:, 0:1] + sy * d[:, 1:2], -sy * d[:, 0:1] + cy * d[:, 1:2],
                       np.broadcast_to(d[:, 2:3], px.shape)], axis=-1)
        dl = np.where(np.abs(dl) < 1e-15, 1e-15, dl)
        inv = 1.0 / dl
        t1 = (-h - ol) * inv
        t2 = (h - ol) * inv
        tnear = np.minimum(t1, t2)
        tfar = np.maximum(t1, t2)
        tmin = tnear.max(axis=-1)
        tmax = tfar.min(axis=-1)
        t = np.where(tmin > _EPS, tmin, tmax)
        t = np.where((tmax >= np.maximum(tmin, _EPS)) & (t > _EPS), t, np.inf)
        nearest = _nearest_hits(t, best)
        if nearest is None:
            return
        rows, j, tj = nearest
        inside = tmin[rows, j] <= _EPS
        axis = np.where(inside, np.argmin(tfar[rows, j], axis=-1),
                        np.argmax(tnear[rows, j], axis=-1))
        sign = -np.sign(dl[rows, j, axis])
        nl = np.zeros((rows.size, 3))
        nl[np.arange(rows.size), axis] = sign
        m = idx[j]
        cm, sm = np.cos(self.box_yaw[m]), np.sin(self.box_yaw[m])
        nw = np.column_stack([cm * nl[:, 0] - sm * nl[:, 1], sm * nl[:, 0] + cm * nl[:, 1],
                              nl[:, 2]])
        best[rows] = tj
        normals[rows] = nw
        refl[rows] = self.box_refl[m]

    def _cast_cylinders(self, o, d, idx, best, normals, refl) -> None:
        cxy = self.cyl_xy[idx]
        r = self.cyl_radius[idx]
        z0, z1 = self.cyl_z[idx, 0], self.cyl_z[idx, 1]
        ox = o[:, 0:1] - cxy[:, 0]
        oy = o[:, 1:2] - cxy[:, 1]
        oz = o[:, 2:3]
        dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        cc = ox * ox + oy * oy - r * r
        disc = b * b - 4.0 * a * cc
        with np.errstate(divide='ignore', invalid='ignore'):
            ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
            zs = oz + ts * dz
            side = (disc >= 0) & (a > 1e-12) & (ts > _EPS) & (zs >= z0) & (zs <= z1)
            t_side = np.where(side, ts, np.inf)
            t_caps = np.full_like(t_side, np.inf)
            for zc in (z0, z1):
                tc = (zc - oz) / np.where(np.abs(dz) < 1e-15, 1e-15, dz)
                xc = ox + tc * dx
                yc = oy + tc * dy
                ok = (tc > _EPS) & (xc * xc + yc * yc <= r * r)
                t_caps = np.where(ok & (tc < t_caps), tc, t_caps)
        t = np.minimum(t_side, t_caps)
        nearest = _nearest_hits(t, best)
        if nearest is None:
            return
        rows, j, tj = nearest
        on_side = t_side[rows, j] <= t_caps[rows, j]
        px = ox[rows, j] + tj * dx[rows, 0]
        py = oy[rows, j] + tj * dy[rows, 0]
        rr = r[j]
        nw = np.zeros((rows.size, 3))
        nw[on_side, 0] = px[on_side] / rr[on_side]
        nw[on_side, 1] = py[on_side] / rr[on_side]
        nw[~on_side, 2] = -np.sign(dz[rows[~on_side], 0])
        best[rows] = tj
        normals[rows] = nw
        refl[rows] = self.cyl_refl[idx[j]]

    # ---- distance to the surfaces (for checking scans) -----------------------------------

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from each (N, 3) site-frame point to the nearest surface."""
        p = np.asarray(points, dtype=float)
        out = np.full(p.shape[0], np.inf)
        for nrm, c in zip(self.plane_normals, self.plane_offsets):
            out = np.minimum(out, np.abs(p @ nrm - c))
        for s in range(0, p.shape[0], _CHUNK):
            q = p[s:s + _CHUNK]
            if len(self.box_yaw):
                px = q[:, 0:1] - self.box_centers[:, 0]
                py = q[:, 1:2] - self.box_centers[:, 1]
                cy, sy = np.cos(self.box_yaw), np.sin(self.box_yaw)
                loc = np.abs(np.stack([cy * px + sy * py, -sy * px + cy * py,
                                       q[:, 2:3] - self.box_centers[:, 2]], axis=-1))
                e = loc - self.box_half
                outside = np.linalg.norm(np.maximum(e, 0.0), axis=-1)
                dist = np.where(np.all(e <= 0, axis=-1), -e.max(axis=-1), outside)
                out[s:s + _CHUNK] = np.minimum(out[s:s + _CHUNK], dist.min(axis=1))
            if len(self.cyl_radius):
                radial = np.hypot(q[:, 0:1] - self.cyl_xy[:, 0], q[:, 1:2] - self.cyl_xy[:, 1])
                er = radial - self.cyl_radius
                zc = self.cyl_z.mean(axis=1)
                ez = np.abs(q[:, 2:3] - zc) - 0.5 * (self.cyl_z[:, 1] - self.cyl_z[:, 0])
                outside = np.hypot(np.maximum(er, 0.0), np.maximum(ez, 0.0))
                dist = np.where((er <= 0) & (ez <= 0), -np.maximum(er, ez), outside)
                out[s:s + _CHUNK] = np.minimum(out[s:s + _CHUNK], dist.min(axis=1))
        return out


class _SceneBuilder:
    def __init__(self, name: str, clearance_xy: Optional[np.ndarray] = None,
                 clearance: float = 1.0) -> None:
        self.name = name
        self.planes: List[Tuple] = []
        self.boxes: List[Tuple] = []
        self.cyls: List[Tuple] = []
        self._path = clearance_xy
        self._clear = clearance

    def _free(self, center_xy, radius) -> bool:
        if self._path is None:
            return True
        d = np.hypot(self._path[:, 0] - center_xy[0], self._path[:, 1] - center_xy[1])
        return bool(d.min() > radius + self._clear)

    def plane(self, normal, offset, refl=0.3) -> None:
        n = np.asarray(normal, dtype=float)
        self.planes.append((n / np.linalg.norm(n), float(offset), refl))

    def box(self, center, half, yaw=0.0, refl=0.5, check=True) -> bool:
        center = np.asarray(center, dtype=float)
        half = np.asarray(half, dtype=float)
        if check and not self._free_box(center, half, yaw):
            return False
        self.boxes.append((center, half, float(yaw), refl))
        return True

    def _free_box(self, center, half, yaw) -> bool:
        if self._path is None:
            return True
        c, s = np.cos(yaw), np.sin(yaw)
        dx = self._path[:, 0] - center[0]
        dy = self._path[:, 1] - center[1]
        lx = np.abs(c * dx + s * dy) - half[0]
        ly = np.abs(-s * dx + c * dy) - half[1]
        d = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
        return bool(d.min() > self._clear)

    def cylinder(self, xy, radius, z0, z1, refl=0.4) -> bool:
        if not self._free(xy, radius):
            return False
        self.cyls.append((np.asarray(xy, dtype=float), float(radius), (z0, z1), refl))
        return True

    def build(self) -> Scene:
        sc = Scene(self.name)
        if self.planes:
            sc.plane_normals = np.array([p[0] for p in self.planes])
            sc.plane_offsets = np.array([p[1] for p in self.planes])
            sc.plane_refl = np.array([p[2] for p in self.planes])
        if self.boxes:
            sc.box_centers = np.array([b[0] for b in self.boxes])
            sc.box_half = np.array([b[1] for b in self.boxes])
            sc.box_yaw = np.array([b[2] for b in self.boxes])
            sc.box_refl = np.array([b[3] for b in self.boxes])
        if self.cyls:
            sc.cyl_xy = np.array([c[0] for c in self.cyls])
            sc.cyl_radius = np.array([c[1] for c in self.cyls])
            sc.cyl_z = np.array([c[2] for c in self.cyls], dtype=float)
            sc.cyl_refl = np.array([c[3] for c in self.cyls])
        return sc


# --------------------------------------------------------------------------------------------
# Paths and trajectories
# --------------------------------------------------------------------------------------------

class PlanarPath:
    """A smooth planar curve ``u -> (x, y)`` re-parameterised by arc length."""

    def __init__(self, curve: Callable[[np.ndarray], np.ndarray], u0: float, u1: float,
                 samples: int = 20000) -> None:
        self._curve = curve
        self.u = np.linspace(u0, u1, samples)
        xy = curve(self.u)
        seg = np.hypot(*np.diff(xy, axis=0).T)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])

    def at(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Positions (K, 2) and headings (K,) at arc lengths ``s``."""
        u = np.interp(s, self.s, self.u)
        xy = self._curve(u)
        du = 1e-5 * max(1.0, float(np.ptp(self.u)))
        tan = self._curve(u + du) - self._curve(u - du)
        return xy, np.arctan2(tan[:, 1], tan[:, 0])

    def xy_samples(self, step: float = 0.5) -> np.ndarray:
        s = np.arange(0.0, self.length, step)
        return self.at(s)[0]


@dataclass
class SensorMotion:
    """
    Continuous sensor motion along a path: ``pose(t)`` gives ``T_site_sensor``.

    Speed ``v(t) = v0 + a sin(2 pi t / Tv)`` (analytic arc length), lateral offset from the
    path, sensor height, and small roll/pitch/yaw/height oscillations (vehicle body motion).
    """

    path: PlanarPath
    speed: float
    speed_amp: float = 0.0
    speed_period: float = 7.0
    s0: float = 0.0
    lateral: float = 0.0
    height: float = 1.73
    roll_amp: float = 0.0
    pitch_amp: float = 0.0
    yaw_amp: float = 0.0
    height_amp: float = 0.0

    def arc_length(self, t: np.ndarray) -> np.ndarray:
        w = 2.0 * np.pi / self.speed_period
        return self.s0 + self.speed * t + self.speed_amp / w * (1.0 - np.cos(w * t))

    def pose(self, t) -> np.ndarray:
        """``T_site_sensor`` at times ``t`` (s), shape (K, 4, 4)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        xy, heading = self.path.at(self.arc_length(t))
        left = np.column_stack([-np.sin(heading), np.cos(heading)])
        xy = xy + self.lateral * left
        roll = self.roll_amp * np.sin(2 * np.pi * t / 3.1 + 0.3)
        pitch = self.pitch_amp * np.sin(2 * np.pi * t / 2.3 + 1.1)
        yaw = heading + self.yaw_amp * np.sin(2 * np.pi * t / 4.7)
        z = self.height + self.height_amp * np.sin(2 * np.pi * t / 1.9)
        T = np.zeros((t.size, 4, 4))
        T[:, :3, :3] = Rotation.from_euler('xyz', np.column_stack(
            np.broadcast_arrays(roll, pitch, yaw))).as_matrix()
        T[:, 0, 3] = xy[:, 0]
        T[:, 1, 3] = xy[:, 1]
        T[:, 2, 3] = z
        T[:, 3, 3] = 1.0
        return T


# --------------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SensorModel:
    """
    Beam pattern, range limits and noise of a range sensor.

    Spinning sensors fire all ``elevations_deg`` beams at each azimuth step; the azimuth
    decreases with time (clockwise seen from above, as Velodyne sensors spin). A 2D scanner
    has one beam at 0 deg and a field of view ``fov_deg`` centred on x.
    """

    name: str
    elevations_deg: Tuple[float, ...]
    azimuth_res_deg: float
    fov_deg: float
    min_range: float
    max_range: float
    range_noise: float
    period: float = 0.1
    elevation_jitter_deg: float = 0.3
    dropout: float = 0.005
    frame_id: str = 'lidar'

    @property
    def planar(self) -> bool:
        return len(self.elevations_deg) == 1 and self.elevations_deg[0] == 0.0

    @property
    def num_azimuths(self) -> int:
        n = int(round(self.fov_deg / self.azimuth_res_deg))
        return n if self.fov_deg >= 360 else n + 1


SENSORS: Dict[str, SensorModel] = {
    # Velodyne VLP-16: 16 beams, -15..+15 deg every 2 deg, 0.2 deg at 10 Hz, 100 m,
    # +-3 cm accuracy (data sheet).
    'vlp16': SensorModel('vlp16', tuple(np.arange(-15.0, 15.1, 2.0)), 0.2, 360.0, 0.5, 100.0,
                         0.02, frame_id='velodyne'),
    # Velodyne HDL-64E: 64 beams from +2 to -24.8 deg, 0.2 deg azimuth used here, 120 m.
    'hdl64': SensorModel('hdl64', tuple(np.linspace(2.0, -24.8, 64)), 0.2, 360.0, 0.9, 120.0,
                         0.02, frame_id='velodyne'),
    # A 2D scanner (Hokuyo UTM-30LX-like): 270 deg, 0.25 deg, 30 m, 1 cm; 10 Hz here.
    'laser2d': SensorModel('laser2d', (0.0,), 0.25, 270.0, 0.1, 30.0, 0.01,
                           elevation_jitter_deg=0.0, frame_id='laser'),
}


# --------------------------------------------------------------------------------------------
# Scenes with their trajectories
# --------------------------------------------------------------------------------------------

def _street_curve(amplitude=6.0, wavelength=160.0):
    def curve(u):
        u = np.asarray(u, dtype=float)
        return np.column_stack([u, amplitude * np.sin(2 * np.pi * u / wavelength)])
    return curve


def street(length: float = 300.0, seed: int = 0, planar: bool = False
           ) -> Tuple[Scene, SensorMotion]:
    """
    Build an urban street: ground, building blocks with gaps, parked cars, poles and trees.

    The road follows a gentle S-curve along x; the sensor drives in the right lane at about
    8 m/s, 1.73 m above the road, with small body roll/pitch (none when ``planar``).
    """
    rng = np.random.default_rng(10_000 + seed)
    path = PlanarPath(_street_curve(), -40.0, length + 60.0)
    traj = SensorMotion(path, speed=8.0, speed_amp=1.5, speed_period=9.0, s0=40.0, lateral=-2.0,
                        height=0.35 if planar else 1.73,
                        roll_amp=0.0 if planar else np.radians(0.4),
                        pitch_amp=0.0 if planar else np.radians(0.6),
                        yaw_amp=np.radians(0.5), height_amp=0.0 if planar else 0.02)
    lane = path.xy_samples(0.5) + 0.0
    # Clearance against the driven lane (offset -2 m), not the centre line.
    _, hd = path.at(np.arange(0.0, path.length, 0.5))
    lane = lane + (-2.0) * np.column_stack([-np.sin(hd), np.cos(hd)])
    b = _SceneBuilder('street', clearance_xy=lane, clearance=1.2)
    b.plane((0, 0, 1), 0.0, refl=0.15)

    def frame_at(s):
        xy, h = path.at(np.array([s]))
        return xy[0], h[0], np.array([-np.sin(h[0]), np.cos(h[0])])

    for side in (1.0, -1.0):
        s = 0.0
        while s < path.length:
            w = rng.uniform(8.0, 24.0)
            gap = rng.uniform(1.5, 9.0)
            depth = rng.uniform(8.0, 16.0)
            height = rng.uniform(5.0, 24.0)
            setback = rng.uniform(9.0, 13.0)
            xy, h, left = frame_at(s + w / 2)
            c = xy + side * (setback + depth / 2) * left
            b.box((c[0], c[1], height / 2), (w / 2, depth / 2, height / 2), h,
                  refl=rng.uniform(0.3, 0.8))
            # Occasional facade detail: a low wall or kiosk in front of the building.
            if rng.random() < 0.3:
                c2 = xy + side * (setback - 1.0) * left
                b.box((c2[0], c2[1], 0.6), (rng.uniform(1.0, 3.0), 0.3, 0.6), h, refl=0.6)
            s += w + gap
        # Sidewalks: 0.15 m curbs in straight pieces with driveway gaps.
        s = rng.uniform(0.0, 4.0)
        while s < path.length:
            ln = rng.uniform(6.0, 14.0)
            xy, h, left = frame_at(s + ln / 2)
            c = xy + side * 7.0 * left
            b.box((c[0], c[1], 0.075), (ln / 2, 2.0, 0.075), h, refl=0.35)
            s += ln + rng.uniform(0.5, 4.0)
        # Street furniture: bins, bollards, hydrants, benches.
        s = rng.uniform(0.0, 5.0)
        while s < path.length:
            xy, h, left = frame_at(s)
            c = xy + side * rng.uniform(5.4, 8.5) * left
            if rng.random() < 0.5:
                b.cylinder(c, rng.uniform(0.08, 0.35), 0.0, rng.uniform(0.6, 1.2), refl=0.5)
            else:
                b.box((c[0], c[1], 0.5), (rng.uniform(0.3, 1.0), rng.uniform(0.2, 0.4), 0.5),
                      h + rng.uniform(-0.3, 0.3), refl=rng.uniform(0.2, 0.8))
            s += rng.uniform(4.0, 12.0)
        s = rng.uniform(0.0, 6.0)
        while s < path.length:
            xy, h, left = frame_at(s)
            if rng.random() < 0.45:
                c = xy + side * 4.6 * left
                b.box((c[0], c[1], 0.85), (2.2, 0.9, 0.65), h + rng.normal(0, 0.03),
                      refl=rng.uniform(0.2, 0.9))
            s += rng.uniform(6.0, 8.0)
        s = rng.uniform(0.0, 20.0)
        while s < path.length:
            xy, h, left = frame_at(s)
            c = xy + side * 6.4 * left
            b.cylinder(c, 0.12, 0.0, 7.0, refl=0.5)
            s += rng.uniform(18.0, 30.0)
        s = rng.uniform(0.0, 10.0)
        while s < path.length:
            if rng.random() < 0.6:
                xy, h, left = frame_at(s)
                c = xy + side * 7.2 * left
                b.cylinder(c, 0.22, 0.0, 2.6, refl=0.35)
                b.box((c[0], c[1], 3.9), (1.6, 1.6, 1.3), rng.uniform(0, np.pi), refl=0.25,
                      check=False)
            s += rng.uniform(9.0, 16.0)
    return b.build(), traj


def _ellipse_curve(a=9.0, b=5.0):
    def curve(u):
        u = np.asarray(u, dtype=float)
        return np.column_stack([a * np.cos(u), b * np.sin(u)])
    return curve


def indoor(seed: int = 0, planar: bool = False) -> Tuple[Scene, SensorMotion]:
    """
    Build an indoor hall 30 m x 20 m x 3 m: walls, partitions, pillars, shelves and furniture.

    The sensor loops an ellipse (9 m x 5 m half axes) at about 1.2 m/s, 0.6 m above the floor
    (0.3 m for a planar 2D scanner), with small roll/pitch (none when ``planar``).
    """
    rng = np.random.default_rng(20_000 + seed)
    path = PlanarPath(_ellipse_curve(), 0.0, 4 * np.pi)      # two laps available
    traj = SensorMotion(path, speed=1.2, speed_amp=0.3, speed_period=6.0, s0=0.0, lateral=0.0,
                        height=0.3 if planar else 0.6,
                        roll_amp=0.0 if planar else np.radians(0.3),
                        pitch_amp=0.0 if planar else np.radians(0.3),
                        yaw_amp=np.radians(1.0), height_amp=0.0 if planar else 0.005)
    b = _SceneBuilder('indoor', clearance_xy=path.xy_samples(0.1), clearance=0.6)
    hx, hy, hz = 15.0, 10.0, 3.0
    b.plane((0, 0, 1), 0.0, refl=0.3)
    b.plane((0, 0, 1), hz, refl=0.5)
    t = 0.1
    for c, half in [((hx + t, 0, hz / 2), (t, hy + 2 * t, hz / 2)),
                    ((-hx - t, 0, hz / 2), (t, hy + 2 * t, hz / 2)),
                    ((0, hy + t, hz / 2), (hx, t, hz / 2)),
                    ((0, -hy - t, hz / 2), (hx, t, hz / 2))]:
        b.box(c, half, 0.0, refl=0.7)
    # Partition walls from the outer walls, and alcoves.
    for x, y, lx, ly in [(-6.0, 8.0, 0.1, 2.0), (4.0, 8.5, 0.1, 1.5), (-10.0, -8.0, 0.1, 2.0),
                         (7.0, -8.25, 0.1, 1.75), (-13.0, 4.0, 2.0, 0.1), (12.5, -3.0, 2.5, 0.1)]:
        b.box((x, y, hz / 2), (lx, ly, hz / 2), 0.0, refl=0.7)
    for xy in [(0.0, 7.5), (0.0, -7.5), (12.0, 4.0), (-12.0, -2.0), (6.0, 0.5), (-6.0, -0.5)]:
        b.cylinder(xy, 0.3, 0.0, hz, refl=0.6)
    # Shelves along the walls, cabinets and boxes anywhere the path leaves room.
    placed = 0
    while placed < 40:
        kind = rng.random()
        if kind < 0.4:
            wall = rng.integers(4)
            along = rng.uniform(-12.0, 12.0) if wall < 2 else rng.uniform(-8.0, 8.0)
            ln = rng.uniform(0.8, 2.5)
            if wall == 0:
                c, half = (along, hy - 0.3, 1.0), (ln / 2, 0.3, 1.0)
            elif wall == 1:
                c, half = (along, -hy + 0.3, 1.0), (ln / 2, 0.3, 1.0)
            elif wall == 2:
                c, half = (hx - 0.3, along, 1.0), (0.3, ln / 2, 1.0)
            else:
                c, half = (-hx + 0.3, along, 1.0), (0.3, ln / 2, 1.0)
            ok = b.box(c, half, 0.0, refl=rng.uniform(0.3, 0.8))
        else:
            hgt = rng.uniform(0.4, 1.6)
            c = (rng.uniform(-hx + 1, hx - 1), rng.uniform(-hy + 1, hy - 1), hgt / 2)
            ok = b.box(c, (rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), hgt / 2),
                       rng.uniform(0, np.pi), refl=rng.uniform(0.2, 0.9))
        placed += int(ok)
    return b.build(), traj


SCENES = {'street': street, 'indoor': indoor}


# --------------------------------------------------------------------------------------------
# Scans and sequences
# --------------------------------------------------------------------------------------------

@dataclass
class SimScan:
    """
    One simulated scan, points in the sensor frame at the scan stamp (or at their own time).

    ``times`` (s, relative to ``stamp``) is set only for swept scans; ``ring`` is the beam
    index. For a 2D scanner ``ranges`` (``inf`` for no return) and the angles of the
    :class:`SensorModel` describe the LaserScan; ``points`` holds its valid returns.
    """

    index: int
    stamp: float
    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    times: Optional[np.ndarray]
    T_world_sensor: np.ndarray
    ranges: Optional[np.ndarray] = None
    angle_min: float = 0.0
    angle_increment: float = 0.0
    range_intensity: Optional[np.ndarray] = None


class Simulator:
    """Simulate scans of ``scene`` by ``sensor`` moving along ``trajectory``."""

    def __init__(self, scene: Scene, sensor: SensorModel, trajectory: SensorMotion,
                 rate: float = 10.0, seed: int = 0, t0: float = 0.0,
                 stamp_offset: float = 0.0) -> None:
        self.scene = scene
        self.sensor = sensor
        self.trajectory = trajectory
        self.rate = float(rate)
        self.t0 = float(t0)
        self.seed = int(seed)
        # scan k is swept around k / rate as the sensor's default has it; it is stamped
        # stamp_offset seconds later (see sweep_stamp_offset). The world stays the sensor
        # frame at 0 (the first spinning sweep's middle, where odometry poses are).
        self.stamp_offset = float(stamp_offset)
        self.T_site_world = trajectory.pose(0.0)[0]
        self.T_world_site = invert(self.T_site_world)

    def stamp(self, index: int) -> float:
        return self.t0 + index / self.rate + self.stamp_offset

    def pose_at(self, stamps) -> np.ndarray:
        """``T_world_sensor`` (K, 4, 4) at any stamps (e.g. another pose instant)."""
        return self.T_world_site @ self.trajectory.pose(np.asarray(stamps, float) - self.t0)

    def ground_truth(self, num_frames: int) -> Tuple[np.ndarray, np.ndarray]:
        """Stamps (K,) and ``T_world_sensor`` (K, 4, 4) of the first ``num_frames`` scans."""
        idx = np.arange(num_frames)
        t = idx / self.rate + self.stamp_offset
        return self.t0 + t, self.T_world_site @ self.trajectory.pose(t)

    def scan(self, index: int, sweep: bool = False) -> SimScan:
        s = self.sensor
        rng = np.random.default_rng([self.seed, index])
        n_az = s.num_azimuths
        res = np.radians(s.azimuth_res_deg)
        elev = np.radians(np.asarray(s.elevations_deg))
        elev = elev + np.radians(s.elevation_jitter_deg) * rng.uniform(-1, 1, elev.size)
        if s.fov_deg >= 360.0:
            phase = rng.uniform(0.0, res)
            az = np.pi - phase - res * np.arange(n_az)            # decreasing: clockwise
            az_times = (np.arange(n_az) + 0.5) / n_az * s.period - 0.5 * s.period
        else:
            az = np.radians(-0.5 * s.fov_deg) + res * np.arange(n_az)   # counter-clockwise
            # A 2D scanner's LaserScan is stamped at its first beam (REP 117 time_increment).
            az_times = np.arange(n_az) / max(1, n_az - 1) * s.period * s.fov_deg / 360.0
        ce, se = np.cos(elev), np.sin(elev)
        # Beam directions in the sensor frame, (n_az, n_beams, 3); x forward, y left, z up.
        d_local = np.stack([np.cos(az)[:, None] * ce, np.sin(az)[:, None] * ce,
                            np.broadcast_to(se, (n_az, elev.size))], axis=-1)
        t_rel = np.broadcast_to(az_times[:, None] - self.stamp_offset, (n_az, elev.size))
        t_scan = index / self.rate
        T_stamp = self.trajectory.pose(t_scan + self.stamp_offset)[0]
        if sweep:
            T = self.trajectory.pose(t_scan + az_times)           # per column
        else:
            T = np.broadcast_to(T_stamp, (n_az, 4, 4))
        d_site = np.einsum('aij,abj->abi', T[:, :3, :3], d_local)
        o_site = np.broadcast_to(T[:, None, :3, 3], d_site.shape)
        rng_, nrm, refl = self.scene.raycast(o_site.reshape(-1, 3), d_site.reshape(-1, 3),
                                             s.max_range)
        dl = d_local.reshape(-1, 3)
        cos_inc = np.abs(np.einsum('ij,ij->i', nrm, d_site.reshape(-1, 3)))
        r = rng_ + rng.normal(0.0, s.range_noise, rng_.shape)
        ok = (np.isfinite(rng_) & (r >= s.min_range) & (r <= s.max_range) & (cos_inc > 0.02)
              & (rng.random(r.shape) >= s.dropout))
        intensity = np.clip(255.0 * refl * (0.3 + 0.7 * cos_inc), 0.0, 255.0)
        intensity = intensity * (1.0 + 0.05 * rng.standard_normal(r.shape))
        ring = np.broadcast_to(np.arange(elev.size), (n_az, elev.size)).reshape(-1)
        pts = dl[ok] * r[ok, None]
        T_world_sensor = self.T_world_site @ T_stamp
        out = SimScan(index=index, stamp=self.stamp(index), points=pts,
                      intensity=np.clip(intensity[ok], 0, 255), ring=ring[ok].astype(np.uint16),
                      times=t_rel.reshape(-1)[ok].copy() if sweep else None,
                      T_world_sensor=T_world_sensor)
        if s.planar:
            ranges = np.where(ok, r, np.inf)
            out.ranges = ranges
            out.range_intensity = np.where(ok, intensity, 0.0)
            out.angle_min = float(az[0])
            out.angle_increment = float(res)
        return out

    def points_in_site(self, scan: SimScan, sweep: bool = False) -> np.ndarray:
        """Scan points mapped into the site frame with the true (per-point) poses."""
        t_stamp = scan.index / self.rate + self.stamp_offset
        if sweep and scan.times is not None:
            T = self.trajectory.pose(t_stamp + scan.times)
            return np.einsum('nij,nj->ni', T[:, :3, :3], scan.points) + T[:, :3, 3]
        T = self.trajectory.pose(t_stamp)[0]
        return scan.points @ T[:3, :3].T + T[:3, 3]


@dataclass
class Sequence:
    """A simulated sequence: simulator, number of frames and whether the sensor sweeps."""

    simulator: Simulator
    num_frames: int
    sweep: bool

    @property
    def sensor(self) -> SensorModel:
        return self.simulator.sensor

    def ground_truth(self) -> Tuple[np.ndarray, np.ndarray]:
        return self.simulator.ground_truth(self.num_frames)

    def scans(self) -> Iterator[SimScan]:
        for k in range(self.num_frames):
            yield self.simulator.scan(k, sweep=self.sweep)


SWEEP_STAMPS = ('start', 'mid', 'end')


def sweep_stamp_offset(sensor: SensorModel, where: Optional[str]) -> float:
    """
    Seconds from a scan's default stamp to the stamp at the sweep's ``where``.

    A spinning sensor's default stamp is its sweep's middle (the sweep is one period), a 2D
    scanner's its first beam (the sweep covers ``fov_deg`` of the period); ``None`` keeps it.
    """
    if where is None:
        return 0.0
    if where not in SWEEP_STAMPS:
        raise ValueError(f'unknown sweep stamp {where!r}; choose one of {list(SWEEP_STAMPS)}')
    if sensor.fov_deg >= 360.0:
        lo, hi = -0.5 * sensor.period, 0.5 * sensor.period
    else:
        lo, hi = 0.0, sensor.period * sensor.fov_deg / 360.0
    return {'start': lo, 'mid': 0.5 * (lo + hi), 'end': hi}[where]


def make_sequence(scene: str = 'street', sensor='vlp16', frames: int = 50,
                  sweep: bool = False, seed: int = 0, rate: float = 10.0, t0: float = 1.0e9,
                  sweep_stamp: Optional[str] = None) -> Sequence:
    """
    Build a simulated sequence (scene and trajectory layout depend on ``seed``).

    ``sensor`` is a name of :data:`SENSORS` or a :class:`SensorModel` (e.g. one with fewer
    beams, for quick tests). ``t0`` is the first scan's default stamp in seconds (default
    1e9, i.e. 2001-09-09, so that stamps look like wall-clock times). ``sweep_stamp``
    ('start', 'mid', 'end'; swept sequences only) moves every stamp to that point of its
    sweep, which itself stays where it was: the same points, stamped as another driver would.
    """
    if scene not in SCENES:
        raise ValueError(f'unknown scene {scene!r}; choose one of {sorted(SCENES)}')
    if not isinstance(sensor, SensorModel) and sensor not in SENSORS:
        raise ValueError(f'unknown sensor {sensor!r}; choose one of {sorted(SENSORS)}')
    if frames < 1:
        raise ValueError(f'frames must be >= 1, got {frames}')
    model = sensor if isinstance(sensor, SensorModel) else SENSORS[sensor]
    if sweep_stamp is not None and not sweep:
        raise ValueError('sweep_stamp applies to swept sequences (sweep=True) only')
    offset = sweep_stamp_offset(model, sweep_stamp)
    if scene == 'street':
        length = 8.0 * frames / rate + 60.0
        sc, traj = street(length=max(length, 120.0), seed=seed, planar=model.planar)
    else:
        sc, traj = indoor(seed=seed, planar=model.planar)
    return Sequence(Simulator(sc, model, traj, rate=rate, seed=seed, t0=t0,
                              stamp_offset=offset), frames, sweep)
