# Parameters of the topnet_detector node (README: "Parameters"). Every key with its default.
/**:
  ros__parameters:
    model_path: ''
