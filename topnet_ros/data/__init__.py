"""topnet_ros.data."""
