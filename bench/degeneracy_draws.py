"""How firmly the degeneracy remapping holds in the tests' corridor and tunnel (issue 9, item 4).

The scenes of ``test/test_degeneracy.py`` (a 2-D corridor, scan to local map and to the
previous scan, and a 3-D square tunnel with a 16-beam sensor): the robot stands for a few
scans, then drives along the corridor; its first moving scan is predicted from the truth and
later ones by the constant-velocity prior. Each scene is run on seed 0 as is and then
``--draws - 1`` times with every point moved by about a nanometre (as ``bench/laser_2d.py
--perturb``), because the outcome is chaotic: a decision flipped by float noise (an inlier
more or less, a share on one side of a threshold) can change the run. Printed per run: the
largest along-corridor error [m] and the smallest information ratio of the moving scans.
The tests assert < 0.02 m (2-D, local map) and < 0.2 m (tunnel) on the unperturbed run.

    python bench/degeneracy_draws.py [--draws 8] [--set degeneracy.hold=0.5]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'test'))
sys.path.insert(0, str(REPO))

from rangereg_ros.cli import parse_sets  # noqa: E402
import test_degeneracy as td  # noqa: E402  (the scenes and the tracking loop of the tests)


def perturbed(scan, draw):
    """Return ``scan`` with every point moved by N(0, 1 nm) per axis (draw 0: unchanged)."""
    if draw == 0:
        return scan
    g = np.random.default_rng(1000 + draw)
    return lambda x, rng: (lambda p: p + g.normal(0.0, 1e-9, p.shape))(scan(x, rng))


def main(argv=None) -> int:
    """Run every scene ``--draws`` times and print one line per scene."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--draws', type=int, default=8, help='runs per scene (the first as is)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='pipeline parameter for every run (repeatable)')
    args = ap.parse_args(argv)
    extra = parse_sets(args.set)
    scenes = [('2-D corridor, local map', td.corridor_2d, 'planar_2d', None, 16,
               {'reference': 'local_map'}),
              ('2-D corridor, previous scan', td.corridor_2d, 'planar_2d', None, 16,
               {'reference': 'previous'}),
              ('3-D tunnel (threshold 50)', td.tunnel_scan, 'lidar_odometry', td.TUNNEL, 24, {})]
    for name, scan, preset, threshold, frames, pipe in scenes:
        errs, ratios = [], []
        for draw in range(args.draws):
            res = td.run(perturbed(scan, draw), preset, threshold, frames, **pipe, **extra)
            errs.append(float(np.abs(td.along_error(res)).max()))
            ratios.append(min(r.degeneracy_ratio for r in res[td.REST + 2:]))
        print(f'{name:30s} worst along error [m]: '
              + ' '.join(f'{e:.3f}' for e in errs)
              + f'   min ratio: {min(ratios):.0f}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
