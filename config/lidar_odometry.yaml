# LiDAR odometry against the node's local map (reference: local_map): single-level GICP.
# The map is already voxelised and keeps per-point covariances, so only the scan is sampled
# (apply_to: source) and the target's features are used as the map gives them. The constant-
# velocity prior starts each scan close, so one level at the map's voxel edge suffices, with a
# gate of one voxel edge (KISS-ICP, Vizzo et al. 2023, Sec. III-B, gates at 3 sigma of the
# prior's error instead) and a 2 mm step tolerance (0.5 mm cost 10.4 instead of 5.8 iterations
# per scan, 120 vs 94 ms, on bench/node_throughput.py's street canyon at the same error, and the
# same drift on bench/odometry.py's sequences). Measured against 1.5 and 2 edges and 1.5x
# coarser source voxels: see bench/odometry.py and bench/node_throughput.py.
# The map features a point when a scan is first matched to it (lazy_features), not when it
# enters the map: on the real two-scan outdoor pair 14.2 -> 11.4 ms a run, sequences the same
# time at lower drift (bench/odometry.py; README, session 9).
/**:
  ros__parameters:
    sampling:
      method: voxel
      apply_to: source
    matching:
      method: closest_point
    weighting:
      method: constant
    rejection:
      methods: [max_distance]
      max_distance:
        factor: 1.0
    metric: plane_to_plane
    solver: gauss_newton
    features:
      k_neighbors: 10
      covariance_epsilon: 1.0e-3
    convergence:
      max_iterations: 30
      translation_tol: 2.0e-3
      rotation_tol: 1.0e-4
    schedule:
      scales: [1.0]
    local_map:
      lazy_features: true
