# The default, chosen by measurement (bench/pairwise.py on the 23 bunny pairs, the outdoor
# LiDAR pair): coarse-to-fine generalized ICP (Segal 2009) with a trimmed gate (Chetverikov
# 2002) and Cauchy weights on a MAD scale; lengths are automatic (voxel for ~8000 points,
# gate 5 voxels, levels at 4x, 2x, 1x).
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
        ratio: 0.8
    metric: plane_to_plane
    solver: gauss_newton
    features:
      k_neighbors: 10
      covariance_epsilon: 1.0e-3
    convergence:
      max_iterations: 50
    schedule:
      scales: [4.0, 2.0, 1.0]
