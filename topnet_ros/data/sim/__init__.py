"""The LiDAR scene simulator behind ``topnet simulate``.

Layers, bottom up: raycast (numba kernels on flat arrays), primitives (building those
arrays), materials, sensor (the HDL-64E in KITTI), shapes and background (what stands in a
street), scene (a random street), labels (KITTI label_2 lines from a scene).
"""
