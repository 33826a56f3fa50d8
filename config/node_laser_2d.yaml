# scan_aligner for a 2-D laser scanner (sensor_msgs/LaserScan on `scan`), planar x, y, yaw.
# The registration and the odometry pipeline (local map, ranges, motion prior) come from the
# planar_2d preset; wheel odometry as the prior: -p initial_guess.topic:=/odom.
# Use:  scan_aligner --ros-args --params-file config/node_laser_2d.yaml
/**:
  ros__parameters:
    preset: planar_2d
    input: laser_scan
    odom_frame: odom
    qos:
      reliability: best_effort
    deskew: false
    diagnostics:
      warn_rmse: 0.05
      error_rmse: 0.3
    base_frame: base_link
    publish_tf: true
    invert_tf: false
    extrinsic:
      timeout: 1.0
    covariance:
      min_variance: 1.0e-06
    visualization:
      local_map_period: 1.0
