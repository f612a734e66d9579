"""The numbers and names of the KITTI set-up that every layer shares, defined once.

Plain Python (no numpy, torch or ROS), so that the grid, the data readers, the detector, the
message adapters and the commands can all take their defaults from here.
"""

from __future__ import annotations

# Height of the velodyne above the road in KITTI's recording car, m: the default sensor
# height of the ground plane, the grid's z normalisation and the simulator's sensor.
KITTI_SENSOR_HEIGHT_M = 1.73
KITTI_IMAGE_SIZE = (1242, 375)  # image_2 width, height in px
