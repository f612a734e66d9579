"""Grid maps: points -> the multi-layer top-view grid of the paper (section 3)."""

from topnet_ros.config import GridSpec

__all__ = ['GridSpec']
