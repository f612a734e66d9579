"""topnet_ros: LiDAR object detection on multi-layer top-view grid maps (TopNet, ITSC 2018)."""

__version__ = '0.1.0'
