# Point-to-plane ICP (Chen and Medioni 1992) with Gauss-Newton steps on SE(3).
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
    metric: point_to_plane
    solver: gauss_newton
    convergence:
      max_iterations: 50
