# scan_aligner for 3-D LiDAR odometry (scan to local map), on top of the `lidar_odometry` preset
# (single-level GICP against the incremental map, which keeps per-point covariances; measured
# faster than `default` at the same or lower drift: bench/odometry.py, bench/node_throughput.py).
# Use:  scan_aligner --ros-args --params-file config/node_default.yaml
# (`/**:` keys apply to any node name, also after `-r __node:=...`.)
# For large clouds across processes also select the shipped Fast DDS profile:
#   export FASTRTPS_DEFAULT_PROFILES_FILE=<prefix>/share/rangereg_ros/config/fastdds_large_clouds.xml
/**:
  ros__parameters:
    preset: lidar_odometry
    input: points
    odom_frame: odom
    qos:
      reliability: best_effort
      depth: 5
    reference: local_map
    min_range: 0.5
    max_range: 100.0
    motion_prior: auto
    # deskew with per-point times when the clouds carry them (t, time, timestamp, stamps,
    # offset_time; any type, unit and header-stamp convention; deskew_time_field names
    # another field, deskew_stamp: start|end overrides where the stamp lies)
    deskew: auto
    deskew_stamp: auto
    deskew_time_field: ''
    local_map:
      # 1 m outdoors; indoors (most returns within ~15 m) 0.5 m: on the simulated hall 1.8-6x
      # less drift for 1.2-1.7x the time, still 0.34-0.43x kiss-icp's (README, voxel size)
      voxel_size: 1.0
      points_per_voxel: 20
      max_points: 300000
      max_range: 100.0
      rebuild_fraction: 0.1
    path:
      max_length: 5000
    save_map:
      path: rangereg_map.ply
    diagnostics:
      period: 1.0
      warn_rmse: 0.2
      error_rmse: 1.0
      warn_fitness: 0.5
      error_fitness: 0.2
    crosscheck:
      kiss_icp: false
      threshold: 0.5
    base_frame: base_link
    publish_tf: true
    invert_tf: false
    extrinsic:
      timeout: 1.0
    covariance:
      min_variance: 1.0e-06
    visualization:
      local_map_period: 1.0
