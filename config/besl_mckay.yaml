# The original ICP (Besl and McKay 1992): all points, closest points, no weighting or
# rejection, point-to-point with Horn's quaternion, stop on relative error change.
/**:
  ros__parameters:
    sampling:
      method: all
    matching:
      method: closest_point
    weighting:
      method: constant
    rejection:
      methods: []
    metric: point_to_point
    solver: quaternion
    convergence:
      max_iterations: 100
      translation_tol: 0.0
      rotation_tol: 0.0
      relative_error_tol: 1.0e-6
