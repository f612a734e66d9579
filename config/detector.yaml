# Parameters of the topnet_detector node with their defaults (README: "Parameters").
# Generated from topnet_ros/node_core.py NodeConfig by tools/node_params.py.
/**:
  ros__parameters:
    # model file: .pt (torch) or .onnx (ONNX Runtime); empty: the built-in model
    model_path: ''
    # where the network runs: auto (cuda if present), cpu or cuda
    device: 'auto'
    # CPU threads of the network (torch or ONNX Runtime); 0: torch's default (all cores)
    num_threads: 1
    # PointCloud2 field read as intensity; empty: the first of intensity, i, reflectance
    intensity_field: ''
    # factor taking the intensity to [0, 1] (1/255 for a 0-255 driver)
    intensity_scale: 1.0
    # field-of-view crop: angle (fov_min_deg..fov_max_deg) or off
    fov: 'angle'
    # right edge of the crop, degrees about +x (KITTI camera)
    fov_min_deg: -40.0
    # left edge of the crop, degrees about +x (KITTI camera)
    fov_max_deg: 41.0
    # ray origin x in the cloud frame, m
    sensor_origin_x: 0.0
    # ray origin y in the cloud frame, m
    sensor_origin_y: 0.0
    # sensor height above the ground, m (KITTI: 1.73)
    sensor_height: 1.73
    score_threshold:
      # minimum score of a Car; negative: the model file's tuned one, else 0.3
      car: -1.0
      # minimum score of a Pedestrian; negative: the model file's tuned one, else 0.3
      pedestrian: -1.0
      # minimum score of a Cyclist; negative: the model file's tuned one, else 0.3
      cyclist: -1.0
      # minimum score of a Truck; negative: the model file's tuned one, else 0.3
      truck: -1.0
      # minimum score of a Misc; negative: the model file's tuned one, else 0.3
      misc: -1.0
      # minimum score of a Tram; negative: the model file's tuned one, else 0.3
      tram: -1.0
    # NMS IoU above which the lower-scored box is dropped; negative: the model's own
    nms_iou: -1.0
    # drop pedestrians and cyclists over 2.2 m tall or spanning under 0.9 m, cars spanning under 0.3 m
    height_gate: true
    # grid layers published as nav_msgs/OccupancyGrid on grid/<layer>
    publish_layers: ['intensity', 'z_min', 'z_max', 'detections', 'observations', 'decay_rate']
    # publish RViz markers on detections/markers
    publish_markers: true
    # publish grid_map_msgs/GridMap on grid_map
    publish_grid_map: true
    # reliability of the points subscription: best_effort or reliable
    qos_reliability: 'best_effort'
    # queue depth of the points subscription
    qos_depth: 5
    # frame to work and publish in (tf2); empty: the cloud frame
    target_frame: ''
    # how long to wait for the target_frame transform, s
    tf_timeout_s: 0.05
    # period of /diagnostics, s
    diagnostics_period_s: 1.0
