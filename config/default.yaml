# The default (see README: chosen by the bunny and LiDAR benchmarks): coarse-to-fine GICP.
/**:
  ros__parameters:
    sampling:
      method: voxel
      apply_to: both
    matching:
      method: closest_point
    weighting:
      method: constant
    rejection:
      methods: [max_distance]
    metric: plane_to_plane
    solver: gauss_newton
    features:
      k_neighbors: 10
      covariance_epsilon: 1.0e-3
    convergence:
      max_iterations: 50
    schedule:
      scales: [4.0, 2.0, 1.0]
