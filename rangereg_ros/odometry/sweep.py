"""
Sweeps: the offline odometry of every (input, configuration) pair, on a Dask cluster.

A :class:`Pair` is one input (a bag, a CARMEN log or a scan folder, by the path the workers
read it from) with one configuration (a preset and flat overrides, as ``--config`` and
``--set``). :func:`run_pair` runs it on a Dask worker with
:func:`rangereg_ros.odometry.offline.odometry_run`, the call ``rangereg odometry`` makes,
so a pair's trajectory is that command's; :func:`run_sweep` submits the pairs to a
``distributed.Client``, reuses the rows a previous sweep left in ``results.csv`` (same input,
configuration, options and package version), appends each row as its pair finishes (an
interrupted sweep keeps them) and writes one TUM file per pair. A worker that dies has its
pairs rescheduled by Dask (up to ``distributed.scheduler.allowed-failures`` times); a pair
that raises is a row with ``status=error`` and a one-line reason. :func:`leaderboard` and
:func:`plot_report` compare the configurations across inputs. No ROS imports; Dask itself
is imported where a cluster is opened.
"""

from __future__ import annotations

from contextlib import contextmanager
import csv
from dataclasses import dataclass, field
import datetime
import hashlib
import logging
import math
import os
from pathlib import Path
import re
import signal
import time
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple
import uuid

import numpy as np
from rangereg_ros import __version__
from rangereg_ros.core.types import ConfigError, FileFormatError, RegistrationError
from rangereg_ros.eval.trajectory import write_trajectory
import yaml

from .offline import odometry_run

#: Columns of ``results.csv``, in order.
COLUMNS = ('input', 'config', 'overrides', 'options', 'version', 'status', 'error', 'scans',
           'aligned', 'skipped', 'drift_percent', 'drift_deg_per_100m', 'ate_m', 'length_m',
           'ms_per_scan', 'wall_s', 'worker', 'trajectory', 'finished')
KEY_COLUMNS = ('input', 'config', 'overrides', 'options', 'version')

#: Errors whose message says it all (others are prefixed with their type).
_USER_ERRORS = (ConfigError, FileFormatError, RegistrationError, ValueError, OSError)


def yaml_value(value: Any) -> str:
    """Write a value as one line of YAML flow style (which ``--set`` reads back)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10 ** 9).strip()
    return text[:-3].strip() if text.endswith('\n...') else text


def overrides_text(overrides: Dict[str, Any]) -> str:
    """``k=v`` items, sorted by key, each value in YAML flow style."""
    return ' '.join(f'{k}={yaml_value(v)}' for k, v in sorted(overrides.items()))


def preset_label(preset: str) -> str:
    """Return a preset's short name: a YAML path's file stem, a preset name itself."""
    return Path(preset).stem if preset.endswith(('.yaml', '.yml')) or os.sep in preset \
        else preset


@dataclass
class Pair:
    """One input with one configuration, and the options of ``rangereg odometry`` it uses."""

    input: str                     # path as the workers see it
    preset: str                    # preset name or YAML path (the input kind's default given)
    overrides: Dict[str, Any] = field(default_factory=dict)
    gt: Optional[str] = None       # ground-truth file (default: a bag's /ground_truth)
    topic: Optional[str] = None
    scan_rate: float = 10.0
    limit: int = 0
    use_odometry: bool = True

    @property
    def options(self) -> str:
        """Return the options that change the run, beside the configuration ('' for none)."""
        parts = [f'topic={self.topic}' if self.topic else '',
                 f'gt={self.gt}' if self.gt else '',
                 f'scan_rate={self.scan_rate:g}' if self.scan_rate != 10.0 else '',
                 f'limit={self.limit}' if self.limit else '',
                 'wheel_odometry=false' if not self.use_odometry else '']
        return ' '.join(p for p in parts if p)

    @property
    def key(self) -> Tuple[str, ...]:
        """Return what a reusable row must match: input, config, overrides, options, version."""
        return (self.input, self.preset, overrides_text(self.overrides), self.options,
                __version__)

    def trajectory_name(self) -> str:
        """``trajectories/<input>--<preset>--<digest>.tum`` (the digest is the key's)."""
        def safe(text):
            return re.sub(r'[^A-Za-z0-9._-]+', '_', text) or '_'
        digest = hashlib.sha1('\0'.join(self.key).encode()).hexdigest()[:10]
        return (f'trajectories/{safe(Path(self.input).name)}--{safe(preset_label(self.preset))}'
                f'--{digest}.tum')


def row_key(row: Dict[str, str]) -> Tuple[str, ...]:
    return tuple(row.get(c, '') or '' for c in KEY_COLUMNS)


def one_line(err: BaseException) -> str:
    """Return an error's first line, as ``rangereg`` prints it (a bug's type name first)."""
    if isinstance(err, OSError) and err.filename and err.strerror:
        msg = f'{err.filename}: {err.strerror}'
    else:
        msg = str(err).strip()
    msg = msg.splitlines()[0] if msg else type(err).__name__
    return msg if isinstance(err, _USER_ERRORS) else f'{type(err).__name__}: {msg}'


def _worker_address() -> str:
    try:
        from distributed import get_worker   # imported already where this runs on a worker
        return get_worker().address
    except (ImportError, ValueError):
        return 'local'


# --------------------------------------------------------------------------------------------
# One pair (runs on a worker)
# --------------------------------------------------------------------------------------------

def run_pair(pair: Pair) -> Dict[str, Any]:
    """
    Run one pair as ``rangereg odometry`` would; ``{'row': ..., 'stamps': ..., 'poses': ...}``.

    Never raises for the pair's own faults: the row then has ``status=error`` and the reason.
    The trajectory comes back to the client (a few kB), which writes it; scans never leave
    the worker.
    """
    t0 = time.perf_counter()
    row: Dict[str, Any] = {'status': 'ok', 'error': '', 'worker': _worker_address()}
    stamps, poses = np.zeros(0), np.zeros((0, 4, 4))
    try:
        odo = odometry_run(pair.input, pair.preset, pair.overrides, pair.topic, pair.scan_rate,
                           pair.limit, pair.use_odometry, gt_file=pair.gt,
                           on_skip=lambda msg: None)
    except Exception as err:    # any fault of the pair is its row's
        row.update(status='error', error=one_line(err))
    else:
        run = odo.run
        stamps, poses = odo.stamps, odo.poses
        row.update(scans=run.total_input, aligned=len(run.poses), skipped=len(run.skipped),
                   ms_per_scan=run.ms_per_scan)
        ev = odo.evaluation
        if ev is not None:
            row.update(drift_percent=ev.drift['translation_pct'],
                       drift_deg_per_100m=ev.drift['rotation_deg_per_100m'],
                       ate_m=ev.ate_aligned['rmse'], length_m=ev.length_m)
        if odo.error or odo.evaluation_error:
            row.update(status='error', error=odo.error or
                       f'evaluation against the ground truth: {odo.evaluation_error}')
    row['wall_s'] = time.perf_counter() - t0
    return {'row': row, 'stamps': stamps, 'poses': poses}


# --------------------------------------------------------------------------------------------
# results.csv
# --------------------------------------------------------------------------------------------

def _cell(value: Any) -> str:
    if value is None:
        return ''
    if isinstance(value, (float, np.floating)):
        return '' if not math.isfinite(float(value)) else f'{float(value):.6g}'
    return str(value)


def read_results(path) -> List[Dict[str, str]]:
    """Read the rows of a ``results.csv`` (none when the file does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline='') as fh:
        return [dict(r) for r in csv.DictReader(fh)]


def write_results(path, rows: Sequence[Dict[str, Any]]) -> None:
    """Write rows (all :data:`COLUMNS`) atomically: a temporary file, then a rename."""
    path = Path(path)
    tmp = path.with_name(path.name + '.tmp')
    with open(tmp, 'w', newline='') as fh:
        w = csv.DictWriter(fh, COLUMNS, extrasaction='ignore')
        w.writeheader()
        for r in rows:
            w.writerow({c: _cell(r.get(c)) for c in COLUMNS})
    os.replace(tmp, path)


def number(row: Dict[str, Any], col: str) -> float:
    """Return a row's numeric cell as float (nan when empty or not a number)."""
    try:
        v = float(row.get(col, '') or 'nan')
    except (TypeError, ValueError):
        return float('nan')
    return v


@dataclass
class SweepResult:
    """The rows of one sweep, in pair order, and what happened to them."""

    pairs: List[Pair]
    rows: List[Dict[str, str]]
    ran: int = 0
    reused: int = 0

    @property
    def failed(self) -> List[Dict[str, str]]:
        return [r for r in self.rows if r.get('status') != 'ok']


ProgressCallback = Callable[[int, int, Optional[Dict[str, str]], Dict[str, str]], None]
Task = Callable[[Pair], Dict[str, Any]]


def _finish(pair: Pair, result: Dict[str, Any], out: Path) -> Dict[str, str]:
    row = dict(result['row'])
    row.update(zip(KEY_COLUMNS, pair.key))
    poses = np.asarray(result['poses']).reshape(-1, 4, 4)
    if poses.shape[0]:
        write_trajectory(out / pair.trajectory_name(), result['stamps'], poses, 'tum')
        row['trajectory'] = pair.trajectory_name()
    row['finished'] = datetime.datetime.now(datetime.timezone.utc).isoformat(
        timespec='seconds')
    return {c: _cell(row.get(c)) for c in COLUMNS}


def _lost(err: BaseException) -> Dict[str, Any]:
    name = type(err).__name__
    why = (f'the worker running it died too often ({name}: {one_line(err)})'
           if name == 'KilledWorker' else f'lost on the cluster: {one_line(err)}')
    return {'row': {'status': 'error', 'error': why}, 'stamps': np.zeros(0),
            'poses': np.zeros((0, 4, 4))}


def run_sweep(pairs: Sequence[Pair], out_dir, client, force: bool = False,
              task: Task = run_pair, progress: Optional[ProgressCallback] = None
              ) -> SweepResult:
    """
    Run every pair on a Dask cluster; rows go to ``out_dir/results.csv`` as they finish.

    ``client`` is a ``distributed.Client``, or a function returning a context manager that
    yields one (e.g. ``lambda: dask_client(...)``), entered only when some pair must run.
    Rows of ``results.csv`` with a pair's key, ``status=ok`` and their trajectory file are
    reused unless ``force``; the file keeps the rows of other pairs, and each pair run
    replaces its old row. ``task`` runs one pair (:func:`run_pair`; tests wrap it).
    ``progress(done, total, best_row, last_row)`` is called after each pair.
    """
    out = Path(out_dir)
    (out / 'trajectories').mkdir(parents=True, exist_ok=True)
    csv_path = out / 'results.csv'
    seen, unique = set(), []
    for p in pairs:
        if p.key not in seen:
            seen.add(p.key)
            unique.append(p)
    old = read_results(csv_path)
    reused: Dict[Tuple[str, ...], Dict[str, str]] = {}
    if not force:
        for r in old:
            if row_key(r) in seen and r.get('status') == 'ok' and r.get('trajectory') and \
                    (out / r['trajectory']).is_file():
                reused[row_key(r)] = r
    write_results(csv_path, [r for r in old if row_key(r) not in seen] + list(reused.values()))
    done: Dict[Tuple[str, ...], Dict[str, str]] = dict(reused)
    result = SweepResult(unique, [], reused=len(reused))
    if progress is not None and done:
        progress(len(done), len(unique), best_row(done.values()), {})
    todo = [p for p in unique if p.key not in reused]
    if todo and hasattr(client, 'submit'):
        _submit(client, todo, task, out, done, result, progress, len(unique))
    elif todo:
        with client() as opened:
            _submit(opened, todo, task, out, done, result, progress, len(unique))
    result.rows = [done[p.key] for p in unique]
    return result


def _submit(client, todo: List[Pair], task: Task, out: Path, done, result: SweepResult,
            progress: Optional[ProgressCallback], total: int) -> None:
    from distributed import as_completed   # slow to import: only for a sweep
    token = uuid.uuid4().hex[:8]
    futures = {client.submit(task, p, key=f'rangereg-pair-{token}-{i}', pure=False): p
               for i, p in enumerate(todo)}
    try:
        with open(out / 'results.csv', 'a', newline='') as fh:
            writer = csv.DictWriter(fh, COLUMNS)
            for fut in as_completed(futures):
                pair = futures[fut]
                try:
                    res = fut.result()
                except Exception as err:   # KilledWorker, a lost connection
                    res = _lost(err)
                row = _finish(pair, res, out)
                writer.writerow(row)
                fh.flush()
                done[pair.key] = row
                result.ran += 1
                if progress is not None:
                    progress(len(done), total, best_row(done.values()), row)
                fut.release()
    except KeyboardInterrupt:
        client.cancel(list(futures))
        raise


# --------------------------------------------------------------------------------------------
# The engine
# --------------------------------------------------------------------------------------------

def _warm() -> int:
    import rangereg_ros.odometry.offline  # noqa: F401 - the first pair then pays no import
    return os.getpid()


def _embedded_worker_plugin(base):
    """Make the embedded cluster's worker plugin: Ctrl-C is the client's to handle."""
    class EmbeddedWorker(base):
        name = 'rangereg-embedded-worker'

        def setup(self, worker) -> None:
            try:    # the embedded workers share the terminal's process group with the client
                signal.signal(signal.SIGINT, signal.SIG_IGN)
            except ValueError:   # not the worker's main thread: leave it as it is
                pass
            _warm()
    return EmbeddedWorker()


@contextmanager
def dask_client(scheduler: Optional[str] = None, workers: Optional[int] = None,
                timeout_s: float = 60.0, connect_s: float = 10.0) -> Iterator[Any]:
    """
    Open a ``distributed.Client`` on the cluster at ``scheduler``, else on an embedded one.

    The embedded cluster is a ``LocalCluster`` of ``workers`` processes (default: the core
    count) with one thread each and the cores / workers numba threads (``NUMBA_NUM_THREADS``
    unless set), listening on 127.0.0.1 only, without a dashboard. A
    scheduler that cannot be reached within ``connect_s``, that has no worker within
    ``timeout_s``, or whose workers cannot import this package raises ValueError.
    """
    import distributed   # slow to import: only for a sweep
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout=f'{connect_s}s')
        except (OSError, TimeoutError, ValueError) as err:
            raise ValueError(f'cannot reach the Dask scheduler at {scheduler}: '
                             f'{one_line(err)}') from None
        try:
            try:
                client.wait_for_workers(1, timeout=timeout_s)
            except TimeoutError:
                raise ValueError(f'the Dask scheduler at {scheduler} has no worker (waited '
                                 f'{timeout_s:g} s)') from None
            try:
                client.run(_warm)
            except Exception as err:   # a worker without the package, or another Python
                raise ValueError(f'the workers of {scheduler} cannot import rangereg_ros '
                                 f'(install it there): {one_line(err)}') from None
            yield client
        finally:
            client.close()
        return
    import dask
    n = workers or os.cpu_count() or 1
    # The nannies run in this process and write their workers' environment into its
    # os.environ (distributed.nanny.pre-spawn-environ): put it back afterwards. Without
    # MALLOC_TRIM_THRESHOLD_, which fixes glibc's trim threshold and so turns its dynamic mmap
    # threshold off: the pairs ran 25-30 % slower with it (bench/sweep.py).
    # Each worker's numba kernels get its share of the cores: two workers on two cores with
    # two numba threads each, whose OpenMP threads spin a while after every kernel (the
    # package's GOMP_SPINCOUNT), ran 4 pairs in 2.82 s against 1.78 s on one worker.
    threads = str(max(1, (os.cpu_count() or 1) // n))
    saved = {k: os.environ.get(k) for k in ['PYTHONHASHSEED', 'NUMBA_NUM_THREADS',
                                            *dask.config.get(
                                                'distributed.nanny.pre-spawn-environ')]}
    try:
        with dask.config.set({'distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_':
                              None,
                              'distributed.nanny.pre-spawn-environ.NUMBA_NUM_THREADS':
                              os.environ.get('NUMBA_NUM_THREADS', threads)}), \
                distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                         host='127.0.0.1', dashboard_address=None,
                                         silence_logs=logging.ERROR) as cluster, \
                distributed.Client(cluster) as client:
            client.register_plugin(_embedded_worker_plugin(distributed.WorkerPlugin))
            yield client
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --------------------------------------------------------------------------------------------
# Comparing the configurations
# --------------------------------------------------------------------------------------------

def _score(row: Dict[str, str]) -> Tuple[float, float]:
    return number(row, 'drift_percent'), number(row, 'ate_m')


def _scored(row: Dict[str, str]) -> bool:
    return row.get('status') == 'ok' and math.isfinite(number(row, 'drift_percent'))


def best_row(rows) -> Optional[Dict[str, str]]:
    """Return the row of lowest drift (then ATE) among the evaluated, successful ones."""
    cands = [r for r in rows if _scored(r)]
    return min(cands, key=_score) if cands else None


def config_label(row: Dict[str, str]) -> str:
    text = row.get('overrides', '')
    return preset_label(row.get('config', '')) + (f' {text}' if text else '')


def best_per_input(rows: Sequence[Dict[str, str]]) -> Dict[str, Dict[str, str]]:
    """Input -> its best row (lowest drift, then ATE); inputs without ground truth have none."""
    out: Dict[str, Dict[str, str]] = {}
    for name in dict.fromkeys(r['input'] for r in rows):
        b = best_row(r for r in rows if r['input'] == name)
        if b is not None:
            out[name] = b
    return out


def leaderboard(rows: Sequence[Dict[str, str]]) -> List[Dict[str, Any]]:
    """
    One entry per configuration, best first.

    The rank is the mean over the inputs with ground truth of the configuration's place by
    drift (then ATE) on that input, a failed pair taking the last place; wins count the inputs
    it is best on. Without any ground truth the configurations are ranked by time per scan.
    """
    labels = list(dict.fromkeys(config_label(r) for r in rows))
    inputs = list(dict.fromkeys(r['input'] for r in rows))
    scored_inputs = [i for i in inputs if any(_scored(r) for r in rows if r['input'] == i)]
    places: Dict[str, List[int]] = {lab: [] for lab in labels}
    for name in scored_inputs:
        mine = [r for r in rows if r['input'] == name]
        order = sorted((r for r in mine if _scored(r)), key=_score)
        for k, r in enumerate(order):
            places[config_label(r)].append(k + 1)
        for r in mine:
            if not _scored(r):
                places[config_label(r)].append(len(labels))
    wins = {lab: 0 for lab in labels}
    for r in best_per_input(rows).values():
        wins[config_label(r)] += 1
    board = []
    for lab in labels:
        mine = [r for r in rows if config_label(r) == lab]
        ok = [r for r in mine if r.get('status') == 'ok']

        def mean(col, rs=ok):
            vals = [number(r, col) for r in rs]
            vals = [v for v in vals if math.isfinite(v)]
            return float(np.mean(vals)) if vals else float('nan')
        board.append({'config': lab, 'rank': float(np.mean(places[lab])) if places[lab]
                      else float('nan'), 'wins': wins[lab], 'drift_percent': mean('drift_percent'),
                      'ate_m': mean('ate_m'), 'ms_per_scan': mean('ms_per_scan'),
                      'ok': len(ok), 'pairs': len(mine)})
    if scored_inputs:
        board.sort(key=lambda b: (b['rank'], -b['wins'], b['drift_percent']))
    else:
        board.sort(key=lambda b: (b['ok'] == 0, b['ms_per_scan']))
    return board


def format_leaderboard(rows: Sequence[Dict[str, str]]) -> str:
    """Format the leaderboard as a text table."""
    board = leaderboard(rows)
    inputs = list(dict.fromkeys(r['input'] for r in rows))
    n_gt = len(best_per_input(rows))
    how = (f'mean place by drift (then ATE) over the {n_gt} input(s) with ground truth'
           if n_gt else 'no ground truth: by time per scan')
    width = max([len(b['config']) for b in board] + [13])
    lines = [f'leaderboard: {len(board)} configuration(s) x {len(inputs)} input(s), ranked by '
             f'{how}',
             f'  #  {"configuration":<{width}}  place  wins  drift %   ATE m    ms/scan  ok']

    def f(v, fmt):
        return format(v, fmt) if math.isfinite(v) else '-'
    for k, b in enumerate(board):
        lines.append(f'{k + 1:>3}  {b["config"]:<{width}}  {f(b["rank"], "5.2f"):>5}  '
                     f'{b["wins"]:>4}  {f(b["drift_percent"], "7.3f"):>7}  '
                     f'{f(b["ate_m"], "7.4f"):>7}  {f(b["ms_per_scan"], "7.1f"):>7}  '
                     f'{b["ok"]}/{b["pairs"]}')
    return '\n'.join(lines)


def plot_report(path, rows: Sequence[Dict[str, str]]) -> None:
    """
    Drift and time per scan of each configuration on each input; the best per input starred.

    Two bar charts, inputs along x and one bar per configuration; a failed pair is an ``x``
    at zero; the best configuration of each input (lowest drift, then ATE) carries a star.
    """
    import matplotlib   # optional and slow to import: only for the report
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    inputs = list(dict.fromkeys(r['input'] for r in rows))
    labels = list(dict.fromkeys(config_label(r) for r in rows))
    best = best_per_input(rows)
    by = {(r['input'], config_label(r)): r for r in rows}
    width = 0.8 / max(1, len(labels))
    ncol = 1 if max(len(lab) for lab in labels) > 45 else 2
    legend_rows = -(-(len(labels) + 2) // ncol)
    fig_w = min(20.0, max(8.0, 1.5 + 0.35 * len(inputs) * len(labels)))
    fig_h = 6.5 + 0.22 * legend_rows
    fig, axes = plt.subplots(2, 1, figsize=(fig_w, fig_h), sharex=True)
    colors = plt.get_cmap('tab10' if len(labels) <= 10 else 'tab20')
    marks = set()

    def once(text):     # each marker's legend entry once
        if text in marks:
            return None
        marks.add(text)
        return text
    for ax, col, name in ((axes[0], 'drift_percent', 'drift [%]'),
                          (axes[1], 'ms_per_scan', 'time per scan [ms]')):
        for j, lab in enumerate(labels):
            xs, ys, fails, stars = [], [], [], []
            for i, name_in in enumerate(inputs):
                r = by.get((name_in, lab))
                x = i - 0.4 + width * (j + 0.5)
                if r is None:
                    continue
                if r.get('status') != 'ok':
                    fails.append(x)
                    continue
                v = number(r, col)
                if math.isfinite(v):
                    xs.append(x)
                    ys.append(v)
                    if best.get(name_in) is r:
                        stars.append((x, v))
            ax.bar(xs, ys, width * 0.9, color=colors(j % colors.N),
                   label=lab if col == 'drift_percent' else None)
            if fails:
                ax.plot(fails, [0.0] * len(fails), 'x', color='tab:red', ms=9, mew=2,
                        clip_on=False, label=once('failed'))
            if stars:
                ax.plot([s[0] for s in stars], [s[1] for s in stars], '*', color='k', ms=13,
                        label=once('best on the input'))
        ax.set_ylabel(name)
        ax.grid(True, axis='y', alpha=0.3)
    if not best:
        axes[0].text(0.5, 0.5, 'no ground truth: no drift', transform=axes[0].transAxes,
                     ha='center', va='center', color='0.4')
    axes[1].set_xticks(range(len(inputs)))
    axes[1].set_xticklabels([Path(i).name for i in inputs], rotation=20, ha='right')
    axes[0].set_title(f'{len(labels)} configuration(s) x {len(inputs)} input(s)\n'
                      '* marks the best configuration of each input (lowest drift, then ATE)',
                      fontsize=10)
    handles, names = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, names, loc='lower center', ncol=ncol, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, (0.1 + 0.2 * legend_rows) / fig_h, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)
