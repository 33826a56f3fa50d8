# scan_aligner for localisation in a prior map: every scan is aligned to a fixed model file.
# Set the model and the start pose:  -p model_path:=/path/map.ply -p initial_pose:=[x,y,z,r,p,y]
/**:
  ros__parameters:
    preset: default
    input: points
    reference: model
    model_path: ''
    initial_pose: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    min_range: 0.5
    max_range: 100.0
    motion_prior: auto
    base_frame: base_link
    publish_tf: true
    invert_tf: false
    extrinsic:
      timeout: 1.0
    covariance:
      min_variance: 1.0e-06
    visualization:
      local_map_period: 1.0
    map_frame: map
