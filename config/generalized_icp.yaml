# Generalized ICP (Segal, Haehnel and Thrun 2009): plane-to-plane covariances.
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
