"""Shared fixtures: data paths, seeded RNG, transform assertions, hermetic ROS settings."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA_DIR = REPO.parent / 'shared' / 'data'
CONFIG_DIR = REPO / 'config'

# Hermetic DDS for every test process: never leave the machine, a distinct domain per run.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
os.environ.setdefault('FASTRTPS_DEFAULT_PROFILES_FILE', str(CONFIG_DIR / 'fastdds_large_clouds.xml'))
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
