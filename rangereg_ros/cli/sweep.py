"""
``rangereg sweep INPUT...``: every (input, configuration) pair's odometry, on Dask.

The configurations are the product of the ``--config`` presets (default: the node's for the
input's kind, as ``rangereg odometry``) and the ``--grid`` values; each pair runs
:func:`rangereg_ros.odometry.offline.odometry_run`, the call of ``rangereg odometry``, on a
Dask worker (:mod:`rangereg_ros.odometry.sweep`). Every configuration is checked here,
before any cluster starts: an unknown preset or key or a value the schema refuses ends with
exit status 2.
"""

from __future__ import annotations

import argparse
import itertools
import os
from pathlib import Path
import sys
import time
from typing import Any, Dict, List, Optional, Tuple

from rangereg_ros.cli import CliError, parse_sets
from rangereg_ros.odometry.config import LASER_PRESET, NODE_DEFAULT_PRESET
from rangereg_ros.odometry.node_config import node_configs
from rangereg_ros.odometry.offline import default_preset, input_kind
from rangereg_ros.odometry.sweep import (config_label, dask_client, format_leaderboard, number,
                                         Pair, plot_report, read_results, row_key, run_sweep)

EPILOG = '''\
exit status: 0 when every pair succeeded; 1 when some failed (their rows in results.csv say
why); 2 for bad arguments, before any work starts (unknown preset or key, a value the
configuration refuses, a scheduler that cannot be reached); 130 when interrupted (the rows
finished so far are kept: run the same command again to resume).

Inputs, YAML configurations and --gt files are read by the workers by path: on a cluster
give absolute paths on storage every worker mounts at the same place.'''


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        'sweep', help='odometry of every (input, configuration) pair on a Dask cluster, '
        'compared', epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Run the offline odometry (as rangereg odometry) of every input with '
        'every configuration on a Dask cluster (embedded, or --scheduler), evaluate each '
        'against its ground truth, and write DIR/results.csv, DIR/trajectories/ and '
        'DIR/report.png; print a leaderboard.')
    p.add_argument('inputs', nargs='+', metavar='INPUT',
                   help='bags (rosbag2 folder or .bag), CARMEN logs or scan folders')
    p.add_argument('--config', action='append', default=[], metavar='PRESET_OR_YAML',
                   help='preset name or YAML file, repeatable (default: '
                   f'{NODE_DEFAULT_PRESET} for point clouds, {LASER_PRESET} for 2-D laser '
                   'scans, as rangereg odometry; the kind is read here: an input only the '
                   f'workers can read gets {NODE_DEFAULT_PRESET}). Edited a YAML file? '
                   '--force: rows are matched by its path')
    p.add_argument('--grid', action='append', default=[], metavar='KEY=V1,V2',
                   help='try each value of a parameter (YAML values as --set, split at '
                   'top-level commas: rejection.methods=[max_distance],[max_distance,trimmed]'
                   '), repeatable: the configurations are the product')
    p.add_argument('--gt', action='append', default=[], metavar='FILE',
                   help='ground truth (TUM/KITTI) of the input with the same name (file '
                   'stem), repeatable (default: a bag\'s /ground_truth topic when present)')
    p.add_argument('--topic', help='scan topic in the bags (default: the only scan topic)')
    p.add_argument('--scan-rate', type=float, default=10.0,
                   help='stamps for a scan folder: index / rate [s] (default 10 Hz)')
    p.add_argument('--no-wheel-odometry', action='store_true',
                   help='ignore the wheel odometry a CARMEN log carries')
    p.add_argument('--scheduler', metavar='tcp://HOST:PORT',
                   help='run on this Dask cluster (default: an embedded one on this machine)')
    p.add_argument('--workers', type=int, default=None,
                   help='worker processes of the embedded cluster (default: the core count)')
    p.add_argument('--force', action='store_true',
                   help='run every pair again (default: reuse the rows of results.csv with '
                   'the same input, configuration, options and package version)')
    p.add_argument('--limit', type=int, default=0, help='process at most N scans per input')
    p.add_argument('--out', required=True, metavar='DIR', help='output folder')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


def split_values(text: str) -> List[str]:
    """Split at the commas outside brackets, braces and quotes: ``[a,b],[c]`` -> 2 values."""
    out, depth, quote, cur = [], 0, '', []
    for ch in text:
        if quote:
            quote = '' if ch == quote else quote
        elif ch in '\'"':
            quote = ch
        elif ch in '[{(':
            depth += 1
        elif ch in ']})':
            depth -= 1
        elif ch == ',' and depth == 0:
            out.append(''.join(cur))
            cur = []
            continue
        cur.append(ch)
    if depth or quote:
        raise CliError(f'--grid value {text!r} has unbalanced brackets or quotes')
    out.append(''.join(cur))
    return out


def parse_grid(items) -> List[Tuple[str, List[Any]]]:
    """``--grid KEY=V1,V2`` items -> ``[(key, [v1, v2]), ...]``, values parsed as ``--set``."""
    grid: List[Tuple[str, List[Any]]] = []
    for item in items or ():
        key, sep, values = item.partition('=')
        key = key.strip()
        if not sep or not key:
            raise CliError(f'--grid expects KEY=V1,V2,..., got {item!r}')
        if key in (k for k, _ in grid):
            raise CliError(f'--grid names {key} twice; give all its values in one --grid')
        texts = split_values(values)
        if any(not t.strip() for t in texts):
            raise CliError(f'--grid {item!r} has an empty value')
        grid.append((key, [parse_sets([f'{key}={t}'])[key] for t in texts]))
    return grid


def grid_overrides(grid: List[Tuple[str, List[Any]]]) -> List[Dict[str, Any]]:
    """Return the product of the grid's values, one overrides dict each (one empty for none)."""
    keys = [k for k, _ in grid]
    return [dict(zip(keys, vals)) for vals in itertools.product(*(v for _, v in grid))]


def _path(text: str) -> str:
    return os.path.abspath(os.path.expanduser(text))


def _preset_arg(text: str) -> str:
    """Make a YAML path absolute (workers elsewhere read it); keep a preset name as it is."""
    p = Path(text).expanduser()
    return str(p.resolve()) if p.suffix in ('.yaml', '.yml') or p.exists() else text


def _kind(path: str, topic: Optional[str]) -> Optional[str]:
    """Return the input's kind where this machine reads it, else None (a worker says why)."""
    try:
        return input_kind(path, topic) if os.path.exists(path) else None
    except Exception:   # a broken input: its pairs become error rows on the workers
        return None


def _match_gt(inputs: List[str], gts: List[str]) -> Dict[str, str]:
    stems = {}
    for i in inputs:
        stems.setdefault(Path(i).stem, []).append(i)
    out: Dict[str, str] = {}
    for g in gts:
        stem = Path(g).stem
        if stem not in stems:
            raise CliError(f'--gt {g} matches no input by name (its stem {stem!r} must be an '
                           f'input\'s: {", ".join(sorted(stems))})')
        for i in stems[stem]:
            if i in out:
                raise CliError(f'input {i} has two --gt files: {out[i]} and {g}')
            out[i] = _path(g)
    return out


def progress_bar(stream=None):
    """Pairs done / total, failures and the running best (lowest drift), on one line."""
    stream = stream or sys.stderr
    state = {'t0': time.monotonic(), 'failed': 0}

    def show(done: int, total: int, best, last) -> None:
        if last and last.get('status') != 'ok':
            state['failed'] += 1
        width = 24
        bar = '#' * int(width * done / max(total, 1))
        tail = f'  {state["failed"]} failed' if state['failed'] else ''
        if best is not None:
            tail += (f'  best {number(best, "drift_percent"):.3f} % '
                     f'({Path(best["input"]).name}: {config_label(best)})')
        line = f'[{bar:<{width}}] {done}/{total} pairs  {time.monotonic() - state["t0"]:.1f} s'
        stream.write(f'\r{(line + tail)[:150]}')
        stream.flush()
    return show


def run(args) -> int:
    if args.limit < 0:
        raise ValueError(f'--limit must be >= 0, got {args.limit}')
    if not args.scan_rate > 0:
        raise ValueError(f'--scan-rate must be > 0, got {args.scan_rate}')
    if args.workers is not None and args.workers < 1:
        raise ValueError(f'--workers must be >= 1, got {args.workers}')
    if args.workers is not None and args.scheduler:
        raise CliError('--workers sizes the embedded cluster; with --scheduler the cluster '
                       'has the workers it has')
    inputs = list(dict.fromkeys(_path(i) for i in args.inputs))
    gts = _match_gt(inputs, args.gt)
    overrides = grid_overrides(parse_grid(args.grid))
    presets = [_preset_arg(c) for c in args.config] or [None]
    kinds = {i: _kind(i, args.topic) for i in inputs}
    # Every configuration that will run, checked before any work starts.
    pairs: List[Pair] = []
    checked = set()
    for preset in dict.fromkeys(presets):
        for ov in overrides:
            for i in inputs:
                name = preset or default_preset(kinds[i] or 'points')
                sig = (name, repr(sorted(ov.items())))
                if sig not in checked:
                    node_configs(name, ov)
                    checked.add(sig)
                pairs.append(Pair(i, name, ov, gts.get(i), args.topic, args.scan_rate,
                                  args.limit, not args.no_wheel_odometry))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bar = None if args.quiet else progress_bar()
    where = args.scheduler or f'an embedded cluster of {args.workers or os.cpu_count()} ' \
        'worker(s)'
    print(f'{len(pairs)} pairs ({len(inputs)} input(s) x {len(presets) * len(overrides)} '
          f'configuration(s)) on {where}', flush=True)
    try:
        result = run_sweep(pairs, out, lambda: dask_client(args.scheduler, args.workers),
                           force=args.force, progress=bar)
    except KeyboardInterrupt:
        if bar is not None:
            sys.stderr.write('\n')
        done = len(read_done(out / 'results.csv', pairs))
        sys.stderr.write(f'rangereg sweep: interrupted; {done} of {len(pairs)} pairs are in '
                         f'{out / "results.csv"} (run again to resume)\n')
        raise
    if bar is not None:
        sys.stderr.write('\n')
    print(format_leaderboard(result.rows))
    plot_report(out / 'report.png', result.rows)
    failed = result.failed
    print(f'{len(result.rows)} pairs: {result.ran} run, {result.reused} reused, {len(failed)} '
          f'failed; {out / "results.csv"}, {out / "trajectories"}/, {out / "report.png"}')
    for r in failed:
        print(f'  failed: {Path(r["input"]).name} with {config_label(r)}: {r["error"]}')
    if failed:
        sys.stderr.write(f'rangereg sweep: {len(failed)} of {len(result.rows)} pairs failed '
                         f'(see {out / "results.csv"})\n')
        return 1
    return 0


def read_done(path: Path, pairs: List[Pair]) -> List[Dict[str, str]]:
    """Return the rows of ``path`` that belong to ``pairs``."""
    keys = {p.key for p in pairs}
    return [r for r in read_results(path) if row_key(r) in keys]
