"""Configuration as data: frozen dataclasses with the paper's defaults.

Everything here is saved inside every checkpoint, so a model file carries the grid spec and
features it was trained with. Nothing in this module imports torch, numba or ROS.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from topnet_ros.errors import ConfigError

# Relative tolerance when checking that an extent is a whole number of cells.
_CELL_TOLERANCE = 1e-6


@dataclass(frozen=True)
class GridSpec:
    """A top-view grid in the sensor frame (metres).

    Cell ``[i, j]`` holds ``x_min + i * cell_size <= x < x_min + (i + 1) * cell_size`` and
    ``y_min + j * cell_size <= y < ...``: rows run along +x (forward), columns along +y (left).
    The paper's grid is 60 m x 60 m in front of the sensor, sensor at the bottom centre.
    """

    x_range: tuple[float, float] = (0.0, 60.0)
    y_range: tuple[float, float] = (-30.0, 30.0)
    cell_size: float = 0.15

    def __post_init__(self) -> None:
        object.__setattr__(self, 'x_range', tuple(float(v) for v in self.x_range))
        object.__setattr__(self, 'y_range', tuple(float(v) for v in self.y_range))
        object.__setattr__(self, 'cell_size', float(self.cell_size))
        if len(self.x_range) != 2 or len(self.y_range) != 2:
            raise ConfigError('GridSpec: x_range and y_range must be (min, max) pairs')
        if not all(math.isfinite(v) for v in (*self.x_range, *self.y_range, self.cell_size)):
            raise ConfigError('GridSpec: ranges and cell_size must be finite')
        if self.cell_size <= 0:
            raise ConfigError(f'GridSpec: cell_size must be > 0 m, got {self.cell_size}')
        for name, (lo, hi) in (('x_range', self.x_range), ('y_range', self.y_range)):
            if hi <= lo:
                raise ConfigError(f'GridSpec: {name} must have max > min, got {(lo, hi)}')
            cells = (hi - lo) / self.cell_size
            if abs(cells - round(cells)) > _CELL_TOLERANCE * max(1.0, cells):
                raise ConfigError(
                    f'GridSpec: {name} extent {hi - lo} m is not a whole number of '
                    f'{self.cell_size} m cells'
                )

    @classmethod
    def preset(cls, cell_size: float) -> GridSpec:
        """The paper's 60 m x 60 m grid at 0.15 m (400 x 400) or 0.10 m (600 x 600)."""
        return cls(cell_size=cell_size)

    @property
    def rows(self) -> int:
        """Number of cells along x."""
        return round((self.x_range[1] - self.x_range[0]) / self.cell_size)

    @property
    def cols(self) -> int:
        """Number of cells along y."""
        return round((self.y_range[1] - self.y_range[0]) / self.cell_size)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (self.rows, self.cols)

    def to_dict(self) -> dict[str, Any]:
        """Plain types, for checkpoints and YAML."""
        return {'x_range': list(self.x_range), 'y_range': list(self.y_range),
                'cell_size': self.cell_size}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GridSpec:
        """Inverse of to_dict; unknown keys are an error."""
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
        except TypeError as err:
            raise ConfigError(f'GridSpec: bad fields {sorted(data)}: {err}') from None


def dataclass_to_dict(obj: Any) -> dict[str, Any]:
    """A frozen config dataclass as plain types (tuples become lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(asdict(obj))
