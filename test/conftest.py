"""Shared fixtures: data paths, seeded RNG, transform assertions, hermetic ROS settings."""

from __future__ import annotations

import os
from pathlib import Path
import subprocess

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir(repo: Path) -> Path:
    """
    Locate the project's shared real data (``../shared/data`` from the repo root).

    Looked up in order: ``$RANGEREG_DATA``; ``<repo>/../shared/data``; and, for a clone
    made from a local checkout (``git clone ~/main /tmp/x``), the same path beside the
    checkout it was cloned from. The first existing folder wins; otherwise the conventional
    path is returned so that failures name it.
    """
    candidates = [Path(os.environ['RANGEREG_DATA'])] if os.environ.get('RANGEREG_DATA') else []
    conventional = repo.parent / 'shared' / 'data'
    candidates.append(conventional)
    try:
        url = subprocess.run(['git', '-C', str(repo), 'config', '--get', 'remote.origin.url'],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        url = ''
    if url and '://' not in url and not url.startswith('git@'):
        candidates.append(Path(url).resolve().parent / 'shared' / 'data')
    return next((c for c in candidates if c.is_dir()), conventional)


DATA_DIR = shared_data_dir(REPO)
CONFIG_DIR = REPO / 'config'

# Hermetic DDS for every test process: never leave the machine, a distinct domain per run.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE',
                      str(CONFIG_DIR / 'fastdds_large_clouds.xml'))
os.environ.setdefault('MPLBACKEND', 'Agg')


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def rotation_error_deg(T, T_ref):
    from rangereg_ros.core.geometry import transform_error
    return np.degrees(transform_error(T, T_ref)[1])


def assert_transform_close(T, T_ref, trans_tol, rot_tol_deg):
    """Assert ``T`` is within ``trans_tol`` metres and ``rot_tol_deg`` degrees of ``T_ref``."""
    from rangereg_ros.core.geometry import transform_error
    dt, dr = transform_error(np.asarray(T), np.asarray(T_ref))
    assert dt <= trans_tol and np.degrees(dr) <= rot_tol_deg, (
        f'transform off by {dt:.6f} m and {np.degrees(dr):.4f} deg '
        f'(tolerance {trans_tol} m, {rot_tol_deg} deg)')


def room_scan(T_world_sensor, n_az=360, n_el=32, noise=0.002, seed=0):
    """
    Simulate a LiDAR-like scan of a 8 x 6 x 3 m room with bumpy walls, in the sensor frame.

    Rays on a spherical grid (random azimuth phase per scan, as real sensors jitter) hit
    the box walls; each hit is moved along the wall normal by a smooth bump so that the
    walls constrain all six degrees of freedom.
    """
    rng = np.random.default_rng(seed)
    az = (np.arange(n_az) + rng.uniform()) / n_az * 2 * np.pi
    el = np.radians(np.linspace(-30, 30, n_el)) + np.radians(rng.uniform(-0.3, 0.3))
    A, E = np.meshgrid(az, el)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    d_w = d @ T_world_sensor[:3, :3].T
    o = T_world_sensor[:3, 3]
    lo, hi = np.array([-4.0, -3.0, -1.2]), np.array([4.0, 3.0, 1.8])
    with np.errstate(divide='ignore', invalid='ignore'):
        t_hi = (hi - o) / d_w
        t_lo = (lo - o) / d_w
    t_exit = np.where(d_w > 0, t_hi, np.where(d_w < 0, t_lo, np.inf))
    axis = np.argmin(t_exit, axis=1)
    t = t_exit[np.arange(len(d)), axis]
    p = o + t[:, None] * d_w
    rows = np.arange(len(d))
    u = p[rows, (axis + 1) % 3]
    v = p[rows, (axis + 2) % 3]
    bump = 0.08 * np.sin(1.7 * u + axis) * np.cos(2.3 * v) + 0.04 * np.sin(3.1 * u * v)
    sign = np.where(d_w[np.arange(len(d)), axis] > 0, -1.0, 1.0)   # inward normal
    p[np.arange(len(d)), axis] += sign * bump
    p += noise * rng.normal(size=p.shape)
    R, tr = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
    return (p - tr) @ R


def pose(x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0):
    """4x4 from translation [m] and roll/pitch/yaw [rad] (REP 103 order)."""
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler('xyz', [roll, pitch, yaw]).as_matrix()
    T[:3, 3] = [x, y, z]
    return T
