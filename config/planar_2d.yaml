# 2-D laser scans and ground robots: x, y, yaw only; point-to-line metric (normals in xy).
/**:
  ros__parameters:
    sampling:
      method: all
    matching:
      method: closest_point
    weighting:
      method: huber
      huber:
        scale_estimate: mad
    rejection:
      methods: [max_distance, trimmed]
      max_distance:
        max_distance: 0.5
      trimmed:
        ratio: 0.9
    metric: point_to_plane
    solver: gauss_newton
    dof: planar
    features:
      k_neighbors: 7
    convergence:
      max_iterations: 50
