"""
``rangereg play BAG``: publish a rosbag2 (sqlite3/mcap) or ROS 1 bag onto ROS topics.

Messages are published as the serialized bytes they are in the bag (ROS 1 messages are
converted to their ROS 2 definitions first), with the recorded timing scaled by ``--rate``.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Dict, Sequence

from rangereg_ros.cli import CliError


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'play', help='publish a bag onto ROS topics with its recorded timing',
        description='Play a rosbag2 (sqlite3 or mcap folder) or ROS 1 .bag onto ROS 2 topics.')
    p.add_argument('bag', metavar='BAG', help='rosbag2 folder or ROS 1 .bag file')
    p.add_argument('--topics', nargs='+', metavar='T', help='topics to play (default: all)')
    p.add_argument('--rate', type=float, default=1.0, help='speed factor (default 1.0)')
    p.add_argument('--loop', action='store_true', help='play again at the end, until stopped')
    p.add_argument('--clock', action='store_true', help='publish /clock (for use_sim_time)')
    p.add_argument('--start', type=float, default=0.0, metavar='S',
                   help='skip the first S seconds of the bag')
    p.add_argument('--remap', action='append', default=[], metavar='FROM:=TO',
                   help='publish topic FROM on TO (repeatable)')
    p.add_argument('--wait-for-subscribers', type=float, default=5.0, metavar='SECONDS',
                   help='wait up to this long for a subscriber on every topic (default 5; '
                   '0: do not wait)')
    p.add_argument('--require-subscribers', action='store_true',
                   help='fail (exit 2) if a topic still has no subscriber after the wait')
    p.add_argument('--quiet', action='store_true', help='no progress output')
    return p


def parse_remaps(remaps: Sequence[str]) -> Dict[str, str]:
    """``['/a:=/b']`` -> ``{'/a': '/b'}``."""
    out = {}
    for r in remaps or ():
        a, sep, b = r.partition(':=')
        if not sep or not a or not b:
            raise CliError(f'remap {r!r} must look like FROM:=TO')
        out[a] = b
    return out


def run(args) -> int:
    # rclpy only here: every other subcommand runs where no ROS is installed
    try:
        import rclpy
        from rangereg_ros.ros.player import BagPlayer, progress_printer
    except ImportError as err:
        raise CliError(f'play needs ROS 2 (rclpy and the message packages): {err}') from None
    remap = parse_remaps(args.remap)
    rclpy.init()
    player = None
    try:
        player = BagPlayer(args.bag, topics=args.topics, rate=args.rate, loop=args.loop,
                           clock=args.clock, start=args.start, remap=remap)
        for t, m in player.skipped_types.items():
            print(f'rangereg play: warning: {t} ({m}) has no rclpy type here; not played',
                  file=sys.stderr)
        if args.wait_for_subscribers > 0:
            missing = player.wait_for_subscribers(args.wait_for_subscribers)
            if missing:
                msg = (f'no subscriber on {", ".join(remap.get(t, t) for t in missing)} after '
                       f'{args.wait_for_subscribers:g} s')
                if args.require_subscribers:
                    raise CliError(msg)
                print(f'rangereg play: warning: {msg}; playing anyway', file=sys.stderr)
        n = player.play(None if args.quiet else progress_printer())
        # Let reliable readers fetch the last samples before the publishers go away.
        time.sleep(0.3)
        if not args.quiet:
            sys.stderr.write('\n')
        print(f'played {n} messages from {args.bag} on {", ".join(player.topics)}')
    finally:
        if player is not None:
            player.close()
        rclpy.try_shutdown()
    return 0
