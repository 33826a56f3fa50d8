# Robust point-to-plane ICP: Cauchy weights with a MAD scale, coarse-to-fine, trimmed
# and neighbour-consistency rejection, for scans with outliers and partial overlap.
/**:
  ros__parameters:
    sampling:
      method: voxel
      apply_to: both
    matching:
      method: closest_point
    weighting:
      method: cauchy
      cauchy:
        scale_estimate: mad
    rejection:
      methods: [max_distance, trimmed]
      trimmed:
        ratio: 0.85
    metric: point_to_plane
    solver: gauss_newton
    schedule:
      scales: [4.0, 2.0, 1.0]
    convergence:
      max_iterations: 30
