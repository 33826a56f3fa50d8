# Point-to-point ICP with the SVD closed form (Arun 1987), voxel sampling and a trimmed gate.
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
      methods: [max_distance, trimmed]
      trimmed:
        ratio: 0.9
    metric: point_to_point
    solver: svd
    convergence:
      max_iterations: 50
