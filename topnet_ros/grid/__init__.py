"""Grid maps: points -> the multi-layer top-view grid of the paper (section 3).

``build_grid(points, spec, features)`` is the entry; the stages live in fov.py (which points),
ground.py (robust ground plane), raycast.py (observations and 2D path lengths) and
features.py (cell layers, GridMap, normalisation to the network tensor).
"""

from topnet_ros.config import FEATURE_SETS, GRID_LAYERS, FeatureSet, GridSpec, feature_set
from topnet_ros.grid.features import DEFAULT_FOV, GridMap, build_grid, layers_to_tensor
from topnet_ros.grid.fov import AngleFov, FovCrop, ImageFov
from topnet_ros.grid.ground import GroundFit, fit_ground_plane

__all__ = [
    'DEFAULT_FOV',
    'FEATURE_SETS',
    'GRID_LAYERS',
    'AngleFov',
    'FeatureSet',
    'FovCrop',
    'GridMap',
    'GridSpec',
    'GroundFit',
    'ImageFov',
    'build_grid',
    'feature_set',
    'fit_ground_plane',
    'layers_to_tensor',
]
