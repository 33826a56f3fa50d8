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
    motion_prior: constant_velocity
