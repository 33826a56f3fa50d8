"""
Odometry over a stream of scans: the layer between the registration core and the node.

:mod:`.pipeline` (``ScanPipeline``, one scan at a time, the node's and the offline tool's
code path), :mod:`.local_map` (the bounded voxel map), :mod:`.motion` (prediction and
deskewing), :mod:`.config` (the pipeline's configuration), :mod:`.node_config` (the node's
whole parameter schema as plain data), :mod:`.diagnostics` (the diagnostics policy, a pure
function of a result), :mod:`.offline` (scans from bags, CARMEN logs and folders through the
pipeline, as ``rangereg odometry``), :mod:`.sweep` (many inputs x configurations on Dask, as
``rangereg sweep``) and :mod:`.frames` (the transform tree and base-frame poses the node
publishes). No ROS imports.
"""

from .config import LocalMapConfig, NODE_DEFAULT_PRESET, PipelineConfig
from .local_map import VoxelMap
from .motion import deskew_points, guess_from_increment, scale_motion
from .pipeline import ScanPipeline, ScanResult

__all__ = ['LocalMapConfig', 'NODE_DEFAULT_PRESET', 'PipelineConfig', 'ScanPipeline',
           'ScanResult', 'VoxelMap', 'deskew_points', 'guess_from_increment', 'scale_motion']
