"""topnet_ros.detector."""
