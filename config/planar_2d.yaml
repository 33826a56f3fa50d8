# 2-D laser scans and ground robots: x, y, yaw only; point-to-line metric (normals in xy).
# Also the 2-D odometry pipeline (`rangereg odometry` picks it for LaserScan topics and CARMEN
# logs; config/node_laser_2d.yaml builds on it): scan to a local map of 10 cm voxels, Cauchy
# weights on a MAD scale and a 0.3 m gate against people walking by and glass, and a second
# registration from rest whenever the motion prior leads to a fit 1.5x worse than usual (a
# jittery stamp or a wrong spin would otherwise put the next scans in the wrong basin).
# Every scan is also searched exhaustively (correlative scan matching, Olson ICRA 2009: x, y
# within 0.3 m and yaw within 12 degrees of the prediction, widened to contain the last pose,
# and after a gap to 1 m/s and 45 deg/s times the gap, at most 2 m and 90 degrees)
# on a 5 cm likelihood table of the map, and registered again from the best pose found when
# ICP ended elsewhere; that alignment replaces the prediction's when its mean likelihood,
# less 0.05 x (its distance from the prediction or the last pose in window half-widths)^2,
# is higher by 0.01 or more. Without wheel odometry, spins and people round a standing robot
# otherwise fold the map.
# Degeneracy at an information ratio of 20, not the 3-D 50: point-to-line on laser lines
# reaches only 40-100 in a straight corridor, ordinary 2-D scenes stay below 10.
/**:
  ros__parameters:
    sampling:
      method: all
    matching:
      method: closest_point
    weighting:
      method: cauchy
      cauchy:
        scale_estimate: mad
    rejection:
      methods: [max_distance, trimmed]
      max_distance:
        max_distance: 0.3
      trimmed:
        ratio: 0.9
    metric: point_to_plane
    solver: gauss_newton
    dof: planar
    features:
      k_neighbors: 7
    convergence:
      max_iterations: 50
    reference: local_map
    min_range: 0.05
    max_range: 30.0
    motion_prior: auto
    motion_prior_retry: 1.5
    local_map:
      voxel_size: 0.1
      points_per_voxel: 4
      max_points: 50000
      max_range: 30.0
      # register against what was seen over the last 10 m of travel, not against an earlier
      # pass that carries a loop's drift (bench/laser_2d.py, README: the real logs' p95
      # agreement with the wheels 0.17-0.21 m instead of 0.23-1.35, laser alone or not)
      max_travel: 10.0
    degeneracy:
      threshold: 20.0
      hold: 1.0
    correlative:
      mode: always
