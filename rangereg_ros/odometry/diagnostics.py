"""
The node's diagnostics policy: one scan's outcome -> level, message and key/values.

A pure function of plain values, so that the node only turns its result into a
``diagnostic_msgs/DiagnosticArray`` and the policy can be tested without ROS. Levels are
``diagnostic_msgs/DiagnosticStatus``'s (OK, WARN, ERROR).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional

OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class Thresholds:
    """When a scan's alignment is reported as WARN or ERROR."""

    warn_rmse: float = 0.2          # [m] inlier RMSE above this: WARN
    error_rmse: float = 1.0         # [m] ... ERROR
    warn_fitness: float = 0.5       # inlier fraction below this: WARN
    error_fitness: float = 0.2      # ... ERROR
    crosscheck: float = 0.5         # [m] kiss-icp deviation above this: WARN

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> 'Thresholds':
        """Read the node's ``diagnostics.*`` and ``crosscheck.threshold`` parameters."""
        return cls(warn_rmse=float(params['diagnostics.warn_rmse']),
                   error_rmse=float(params['diagnostics.error_rmse']),
                   warn_fitness=float(params['diagnostics.warn_fitness']),
                   error_fitness=float(params['diagnostics.error_fitness']),
                   crosscheck=float(params['crosscheck.threshold']))


def direction_name(direction) -> str:
    """
    Name a unit direction (x, y, z[, ...]): its axis when within about 25 deg of one, else it.

    ``(0.99, 0.05, 0.0)`` -> ``'x'``; ``(0.7, 0.7, 0.1)`` -> ``'(0.70, 0.70, 0.10)'``.
    """
    v = [float(a) for a in list(direction)[:3]]
    i = max(range(3), key=lambda k: abs(v[k]))
    if abs(v[i]) >= 0.9:
        return 'xyz'[i]
    return '(' + ', '.join(f'{a:.2f}' for a in v) + ')'


def degeneracy_reason(directions) -> str:
    """
    One line for the degenerate directions of a scan (:attr:`ScanResult.degenerate_directions`).

    ``directions`` holds ``(x, y, z, share)``: a unit vector in the sensor frame and the share
    of the motion along it taken from the prediction. One direction is a corridor or tunnel,
    more are open space: ``'degenerate along x (corridor): pose from the motion prior'``,
    ``'... pose 40 % from the motion prior'`` when the largest share is below 1.
    """
    names = ', '.join(direction_name(d) for d in directions)
    kind = 'corridor' if len(directions) == 1 else 'open space'
    share = max((float(d[3]) if len(d) > 3 else 1.0) for d in directions)
    part = '' if share >= 0.995 else f'{100.0 * share:.0f} % '
    return f'degenerate along {names} ({kind}): pose {part}from the motion prior'


@dataclass
class Diagnosis:
    """Level (OK, WARN or ERROR), a one-line message and the values to report."""

    level: int
    message: str
    values: Dict[str, Any] = field(default_factory=dict)


def diagnose(result: Any, thresholds: Thresholds, counters: Optional[Mapping[str, int]] = None,
             last_error: str = '', processing_time_s: float = 0.0, map_points: int = 0,
             crosscheck_deviation: Optional[float] = None,
             map_update_s: Optional[float] = None) -> Diagnosis:
    """
    Judge the latest scan.

    ``result`` is a :class:`~rangereg_ros.odometry.ScanResult` (or alike: ``registration``
    with ``rmse``, ``fitness``, ``iterations``, ``converged``, ``num_correspondences`` and
    ``degeneracy``; ``timing['register']``), or None when the scan failed (ERROR with
    ``last_error``). A result without a registration is the first scan. ``counters``
    (received, processed, ...) lead the values; ``crosscheck_deviation`` is None when kiss-icp
    does not run; ``map_update_s`` is the time the local map took the scan before, when that
    happens after the pose is published (the node's deferred map update). A result that
    carries the pipeline's degeneracy analysis (``degeneracy_ratio`` > 0,
    ``degenerate_directions``) WARNs when a direction took motion from the prior, naming it
    (:func:`degeneracy_reason`); the core's own ``degenerate`` flag, which the rotations
    about the map origin raise on ordinary street scans, then stays a value. Without that
    analysis (``degeneracy.threshold: 0``) the core's flag WARNs.
    """
    level, reasons = OK, []
    values: Dict[str, Any] = dict(counters or {})
    reg = result.registration if result is not None else None
    if result is None:
        level = ERROR
        reasons.append(last_error or 'no scan aligned')
    elif reg is not None:
        values.update({
            'rmse_m': reg.rmse, 'fitness': reg.fitness, 'iterations': reg.iterations,
            'converged': reg.converged, 'correspondences': reg.num_correspondences,
            'condition_number': reg.degeneracy.condition_number,
            'degenerate': reg.degeneracy.degenerate,
            'processing_time_ms': 1e3 * processing_time_s,
            'register_time_ms': 1e3 * result.timing['register'],
            'map_points': map_points})
        if map_update_s is not None:
            values['map_update_ms'] = 1e3 * map_update_s
        if reg.rmse > thresholds.error_rmse or reg.fitness < thresholds.error_fitness:
            level = ERROR
            reasons.append(f'poor alignment (rmse {reg.rmse:.3f} m, fitness {reg.fitness:.2f})')
        elif reg.rmse > thresholds.warn_rmse or reg.fitness < thresholds.warn_fitness:
            level = WARN
            reasons.append(f'weak alignment (rmse {reg.rmse:.3f} m, fitness {reg.fitness:.2f})')
        if not reg.converged:
            level = max(level, WARN)
            reasons.append(f'not converged in {reg.iterations} iterations')
        weak = tuple(getattr(result, 'degenerate_directions', ()) or ())
        ratio = float(getattr(result, 'degeneracy_ratio', 0.0) or 0.0)
        if ratio > 0.0:
            values.update({'degeneracy_ratio': ratio,
                           'degenerate_directions': ', '.join(direction_name(d) for d in weak)})
        if weak:
            level = max(level, WARN)
            reasons.append(degeneracy_reason(weak))
        elif reg.degeneracy.degenerate and not ratio > 0.0:
            level = max(level, WARN)
            reasons.append(f'degenerate geometry (condition number '
                           f'{reg.degeneracy.condition_number:.3g})')
    else:
        reasons.append('first scan: tracking started')
    if crosscheck_deviation is not None:
        values['crosscheck_deviation_m'] = crosscheck_deviation
        if crosscheck_deviation > thresholds.crosscheck:
            level = max(level, WARN)
            reasons.append(f'kiss-icp disagrees by {crosscheck_deviation:.3f} m')
    return Diagnosis(level, '; '.join(reasons) if reasons else 'ok', values)


def due(level: int, last_level: int, since_last_s: float, period_s: float,
        force: bool = False) -> bool:
    """Publish now? On ``force``, on a level change, or once ``period_s`` has passed."""
    return force or level != last_level or since_last_s >= period_s
