"""Cross-check against kiss-icp (Vizzo et al., RA-L 2023) run on the same scans."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from rangereg_ros.core.geometry import transform_error
from rangereg_ros.core.types import ConfigError, Transform


class KissIcpCrosscheck:
    """
    kiss-icp (Vizzo et al. 2023) run on the same scans, expressed in our odom frame.

    kiss-icp is an optional dependency (a peer, imported here only). Its poses start at the
    identity at its first scan; they are mapped into our odom frame with our first pose.
    """

    def __init__(self, max_range: float = 100.0, min_range: float = 0.0,
                 voxel_size: Optional[float] = None, deskew: bool = False) -> None:
        try:
            # optional heavy dependency (kiss-icp and its compiled core): only the cross-check
            from kiss_icp.config import load_config as kiss_load_config
            from kiss_icp.kiss_icp import KissICP
        except ImportError as err:
            raise ConfigError(f'crosscheck needs the kiss-icp package ({err})') from None
        cfg = kiss_load_config(None)
        cfg.data.max_range = float(max_range)
        cfg.data.min_range = float(min_range)
        cfg.data.deskew = bool(deskew)
        # kiss-icp's own default: voxel = max_range / 100 (its config otherwise keeps 1 m)
        cfg.mapping.voxel_size = float(voxel_size) if voxel_size else float(max_range) / 100.0
        self._factory = lambda: KissICP(cfg)
        self.reset()

    def reset(self) -> None:
        self._odom = self._factory()
        self._T_odom_kiss0: Optional[Transform] = None

    def update(self, points: np.ndarray, T_odom_sensor: Transform,
               times: Optional[np.ndarray] = None) -> Tuple[Transform, float, float]:
        """Register one scan; (kiss pose in our odom frame, deviation [m], [rad])."""
        pts = np.ascontiguousarray(points, dtype=np.float64)
        stamps = np.ascontiguousarray(times, dtype=np.float64) if times is not None \
            else np.array([])
        self._odom.register_frame(pts, stamps)
        if self._T_odom_kiss0 is None:
            self._T_odom_kiss0 = np.asarray(T_odom_sensor, dtype=float).copy()
        T = self._T_odom_kiss0 @ np.asarray(self._odom.last_pose, dtype=float)
        dt, dr = transform_error(T, T_odom_sensor)
        return T, dt, dr
