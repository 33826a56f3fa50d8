"""``rangereg align SOURCE TARGET``: one pairwise registration."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from rangereg_ros.cli import parse_sets
from rangereg_ros.core import io
from rangereg_ros.core.config import load_config
from rangereg_ros.core.geometry import transform_points
from rangereg_ros.core.icp import Registration


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        'align', help='align SOURCE onto TARGET (ICP)',
        description='Align SOURCE onto TARGET and print T_target_source (p_target = T p_source). '
        'TARGET may be a cloud, a mesh (PLY/OBJ/STL with faces) or an analytic primitive '
        'such as "sphere:radius=0.5".')
    p.add_argument('source', help='source cloud (PLY, PCD, XYZ/CSV/TXT, KITTI .bin)')
    p.add_argument('target', help='target cloud, mesh or primitive spec')
    p.add_argument('--init', metavar='FILE', help='text 4x4 init_T_target_source')
    p.add_argument('--config', metavar='PRESET_OR_YAML', default=None,
                   help='preset name or YAML file (default: the default preset)')
    p.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                   help='override a dotted configuration key (YAML value), e.g. '
                   'metric=point_to_point')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--out', metavar='FILE', help='write the aligned source (PLY)')
    return p


def run(args) -> int:
    config = load_config(args.config, parse_sets(args.set))
    init = io.read_transform(args.init) if args.init else np.eye(4)
    source = io.read_points(args.source)
    target = io.read_model(args.target)
    reg = Registration(config)
    result = reg.register(source, target, init)
    if args.out:
        io.write_ply(args.out, transform_points(result.T_target_source, source))
    if args.json:
        print(json.dumps(result.summary()))
    else:
        T = result.T_target_source
        print('T_target_source =')
        for row in T:
            print('  ' + ' '.join(f'{v: .9f}' for v in row))
        d = result.degeneracy
        print(f'converged: {result.converged}  iterations: {result.iterations}  '
              f'rmse: {result.rmse:.6g} m  fitness: {result.fitness:.3f}  '
              f'pairs: {result.num_correspondences}  time: {result.time_s * 1000:.1f} ms')
        print(f'condition number: {d.condition_number:.3g}'
              + ('  DEGENERATE: weak directions (rx ry rz tx ty tz) '
                 + '; '.join(' '.join(f'{v:+.2f}' for v in w) for w in d.weak_directions)
                 if d.degenerate else ''))
        if not result.converged:
            print('warning: not converged within convergence.max_iterations', file=sys.stderr)
    return 0
