# Symmetric ICP (Rusinkiewicz 2019) with the paper's linearisation.
/**:
  ros__parameters:
    sampling:
      method: voxel
      apply_to: both
    matching:
      method: closest_point
    rejection:
      methods: [max_distance]
    metric: symmetric
    solver: linearized
    convergence:
      max_iterations: 50
