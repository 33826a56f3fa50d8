"""
A rejection method defined here, in one place, reaches the core, ``--set`` and a live node.

The ICP loop reads what a variant declares (``Rejector.gate``, ``needs_source_normals``),
never its name, so a variant registered into ``rejection.REJECTORS`` is configurable and
runs everywhere without another file knowing it.
"""

from dataclasses import dataclass, field
import json
import math

import numpy as np
import pytest

from conftest import assert_transform_close, pose, room_scan
from rangereg_ros.cli.main import main
from rangereg_ros.core import io
from rangereg_ros.core.config import load_config
from rangereg_ros.core.geometry import invert
from rangereg_ros.core.icp import Registration
from rangereg_ros.core.rejection import Rejector, REJECTORS

NAME = 'keep_nearest_half'
T_SOURCE = pose(0.1, 0.05, 0.0, yaw=0.05)


@dataclass(frozen=True)
class KeepNearestRejector(Rejector):
    """Keep the ``fraction`` of pairs with the smallest distances (a test-only variant)."""

    fraction: float = field(default=0.5, metadata={
        'doc': 'fraction of the pairs kept, nearest first', 'range': (0.01, 1.0)})
    calls = []   # (pairs seen, pairs kept) per call, across instances

    def __call__(self, corr, ctx):
        n = len(corr)
        keep = np.zeros(n, dtype=bool)
        keep[np.argsort(corr.distances, kind='stable')[:math.ceil(self.fraction * n)]] = True
        KeepNearestRejector.calls.append((n, int(keep.sum())))
        return keep


@pytest.fixture
def keep_nearest():
    """Register the variant for one test; restore the registry afterwards."""
    saved = dict(REJECTORS._classes)   # Registry has no unregister: restore its table
    REJECTORS.register(NAME)(KeepNearestRejector)
    KeepNearestRejector.calls.clear()
    yield KeepNearestRejector
    REJECTORS._classes.clear()
    REJECTORS._classes.update(saved)
    KeepNearestRejector.calls.clear()


@pytest.fixture(scope='module')
def scans():
    return (room_scan(T_SOURCE, n_az=720, n_el=64, seed=2),
            room_scan(np.eye(4), n_az=720, n_el=64, seed=1))


def assert_ran(calls, fraction, num_correspondences, fewer_than):
    """Check that the rejector ran, cut every pair set to ``fraction`` and shaped the result."""
    assert calls, 'the new rejector was never called'
    assert all(kept == math.ceil(fraction * seen) < seen for seen, kept in calls), calls
    # constant weights: the final pairs are exactly the ones the last call kept
    assert num_correspondences == calls[-1][1]
    assert num_correspondences < fewer_than


def test_registered_variant_is_part_of_the_schema(keep_nearest):
    cfg = load_config('point_to_plane')
    assert NAME in cfg.rejection.options
    specs = {s.name: s for s in cfg.specs()}
    assert specs[f'rejection.{NAME}.fraction'].default == 0.5
    assert NAME in specs['rejection.methods'].doc


def test_core_runs_the_new_rejector(keep_nearest, scans):
    source, target = scans
    base = Registration(load_config('point_to_plane')).register(source, target)
    assert not keep_nearest.calls
    cfg = load_config('point_to_plane', {'rejection.methods': ['max_distance', NAME],
                                         f'rejection.{NAME}.fraction': 0.4})
    res = Registration(cfg).register(source, target)
    assert_ran(keep_nearest.calls, 0.4, res.num_correspondences,
               0.5 * base.num_correspondences)
    assert_transform_close(res.T_target_source, T_SOURCE, 0.02, 0.3)


def test_cli_set_selects_the_new_rejector(keep_nearest, scans, tmp_path, capsys):
    source, target = scans
    io.write_pcd(tmp_path / 'source.pcd', source)
    io.write_ply(tmp_path / 'target.ply', target)
    argv = ['align', str(tmp_path / 'source.pcd'), str(tmp_path / 'target.ply'),
            '--config', 'point_to_plane', '--json']
    assert main(argv) == 0
    base = json.loads(capsys.readouterr().out)
    assert not keep_nearest.calls
    assert main(argv + ['--set', f'rejection.methods=[max_distance,{NAME}]',
                        '--set', f'rejection.{NAME}.fraction=0.3']) == 0
    res = json.loads(capsys.readouterr().out)
    assert_ran(keep_nearest.calls, 0.3, res['num_correspondences'],
               0.4 * base['num_correspondences'])
    assert_transform_close(np.array(res['T_target_source']), T_SOURCE, 0.02, 0.3)


def test_live_node_parameter_selects_the_new_rejector(keep_nearest):
    # ROS is optional for the core and the CLI; only this test needs it
    rclpy = pytest.importorskip('rclpy')
    from rclpy.parameter import Parameter
    from test_ros_node import cloud, FAST, Harness, room_scan as node_scan, sensor_pose
    rng = np.random.default_rng(0)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    h = None
    try:
        h = Harness(ctx, FAST + [Parameter(f'rejection.{NAME}.fraction', value=0.4)])
        node = h.node
        assert node.has_parameter(f'rejection.{NAME}.fraction')
        assert node.describe_parameter(f'rejection.{NAME}.fraction').description
        assert node.configs.registration.rejection.options[NAME].fraction == 0.4
        h.feed_pose(cloud(node_scan(0, rng), 1.0))
        h.feed_pose(cloud(node_scan(1, rng), 1.1))
        base = node.last_result.registration.num_correspondences
        assert not keep_nearest.calls
        result = node.set_parameters([Parameter('rejection.methods',
                                                value=['max_distance', NAME])])[0]
        assert result.successful, result.reason
        T = h.feed_pose(cloud(node_scan(2, rng), 1.2))
        # the map has grown since the baseline scan, hence the margin over 0.4 x base
        assert_ran(keep_nearest.calls, 0.4, node.last_result.registration.num_correspondences,
                   0.7 * base)
        assert_transform_close(T, invert(sensor_pose(0)) @ sensor_pose(2), 0.02, 0.2)
    finally:
        if h is not None:
            h.close()
        rclpy.shutdown(context=ctx)
