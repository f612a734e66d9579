"""Unlabelled street furniture: buildings, walls, fences, hedges, trees, poles, signs, clutter.

Everything is written in road coordinates (u along the road, lat to its left, metres) through
a :class:`RoadFrame` and added with object index -1, so no label box ever claims it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from topnet_ros.data.sim import materials as mt
from topnet_ros.data.sim.primitives import Placement, PrimitiveBuffer


@dataclass(frozen=True)
class RoadFrame:
    """World position of road coordinates: origin on the centre line, heading psi."""

    ox: float
    oy: float
    psi: float

    def to_world(self, u: float, lat: float) -> tuple[float, float]:
        """(x, y) world of road coordinates (u, lat)."""
        c, s = math.cos(self.psi), math.sin(self.psi)
        return self.ox + c * u - s * lat, self.oy + s * u + c * lat

    def to_road(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, lat) of world points (x, y)."""
        c, s = math.cos(self.psi), math.sin(self.psi)
        dx, dy = np.asarray(x) - self.ox, np.asarray(y) - self.oy
        return c * dx + s * dy, -s * dx + c * dy


@dataclass(frozen=True)
class Side:
    """One side of the road beyond the kerb: where the sidewalk ends and what stands there.

    Attributes:
        sign: +1 for the left side (lat > 0), -1 for the right.
        kerb_lat: lateral position of the kerb (road edge), m.
        outer_lat: lateral position of the sidewalk's outer edge, m.
        frontage: 'building', 'vegetation', 'lot' or 'open'.
        level: ground offset of the sidewalk and beyond, m.
    """

    sign: float
    kerb_lat: float
    outer_lat: float
    frontage: str
    level: float


def _place(
    buf: PrimitiveBuffer, road: RoadFrame, u: float, lat: float, z: float, yaw_rel: float = 0.0
) -> Placement:
    x, y = road.to_world(u, lat)
    return Placement(buf, x, y, z, road.psi + yaw_rel, -1)


def add_building_row(
    buf: PrimitiveBuffer,
    road: RoadFrame,
    side: Side,
    z_of: Callable[[float, float], float],
    rng: np.random.Generator,
    u_range: tuple[float, float],
    setback: float,
    gaps: float = 0.25,
) -> None:
    """Blocks of buildings along the side, set back from the sidewalk; ``gaps``: chance of a
    gap (side street, driveway, garden) before each block."""
    u = u_range[0] + rng.uniform(-10.0, 0.0)
    while u < u_range[1]:
        length = rng.uniform(8.0, 40.0) if gaps < 0.4 else rng.uniform(8.0, 16.0)
        if rng.random() < gaps:
            u += rng.uniform(3.0, 15.0)
        depth = rng.uniform(8.0, 20.0)
        height = rng.uniform(4.0, 22.0)
        back = setback + rng.uniform(0.0, 2.5)
        lat = side.outer_lat + side.sign * (back + depth / 2)
        uc = u + length / 2
        albedo = mt.draw_albedo(rng, mt.FACADE)
        p = _place(buf, road, uc, lat, z_of(uc, lat))
        p.box(
            (0.0, 0.0, height / 2 - 0.3),
            (length / 2, depth / 2, height / 2 + 0.3),
            mt.FACADE,
            albedo,
        )
        if rng.random() < 0.4:  # a shop front, entrance or balcony row in front
            off = side.sign * (-depth / 2 - 0.3)
            p.box(
                (rng.uniform(-length / 3, length / 3), off, 1.2),
                (min(3.0, length / 3), 0.3, 1.2),
                mt.GLASS,
                mt.draw_albedo(rng, mt.GLASS),
                transp=0.3,
            )
        u += length


def add_tree(
    buf: PrimitiveBuffer,
    road: RoadFrame,
    u: float,
    lat: float,
    z: float,
    rng: np.random.Generator,
    scale: float = 1.0,
) -> None:
    """A tree: trunk and a crown that rays partly pass and enter."""
    p = _place(buf, road, u, lat, z, rng.uniform(0, math.pi))
    trunk_h = rng.uniform(1.8, 3.5) * scale
    trunk_r = rng.uniform(0.1, 0.25) * scale
    p.vcyl(
        (0.0, 0.0, trunk_h / 2 + 0.05),
        (trunk_r, trunk_r),
        trunk_h / 2 + 0.05,
        mt.BARK,
        mt.draw_albedo(rng, mt.BARK),
    )
    rx = rng.uniform(1.5, 3.5) * scale
    ry = rx * rng.uniform(0.8, 1.2)
    rz = rng.uniform(1.5, 4.0) * scale
    foliage = mt.draw_albedo(rng, mt.FOLIAGE)
    transp = rng.uniform(0.1, 0.35)
    # The main crown (last, so callers can read its extent), after a few irregular lobes.
    for _ in range(int(rng.integers(0, 4))):
        off = rng.uniform(-0.5, 0.5, 3) * (rx, ry, rz)
        semi = (rx * rng.uniform(0.4, 0.7), ry * rng.uniform(0.4, 0.7), rz * rng.uniform(0.4, 0.7))
        # No lobe hangs below the main crown (1.2 rx is the farthest reach sideways).
        off[2] = max(off[2], semi[2] - rz)
        p.ellipsoid(
            (off[0], off[1], trunk_h + rz * 0.85 + off[2]),
            semi,
            mt.FOLIAGE,
            foliage,
            transp=transp,
            depth=0.35,
        )
    p.ellipsoid(
        (0.0, 0.0, trunk_h + rz * 0.85),
        (rx, ry, rz),
        mt.FOLIAGE,
        foliage,
        transp=transp,
        depth=0.35,
    )


def add_bush(
    buf: PrimitiveBuffer, road: RoadFrame, u: float, lat: float, z: float, rng: np.random.Generator
) -> None:
    """A bush: a low, partly transparent crown on the ground."""
    p = _place(buf, road, u, lat, z, rng.uniform(0, math.pi))
    r = rng.uniform(0.4, 1.5)
    h = rng.uniform(0.5, 1.8)
    p.ellipsoid(
        (0.0, 0.0, h * 0.45),
        (r, r * rng.uniform(0.6, 1.2), h * 0.55),
        mt.FOLIAGE,
        mt.draw_albedo(rng, mt.FOLIAGE),
        transp=rng.uniform(0.1, 0.3),
        depth=0.3,
    )


def add_pole(
    buf: PrimitiveBuffer,
    road: RoadFrame,
    u: float,
    lat: float,
    z: float,
    rng: np.random.Generator,
    facing: float,
) -> None:
    """A street light, traffic sign or post; signs face the traffic (retro-reflective)."""
    p = _place(buf, road, u, lat, z)
    kind = rng.random()
    metal = mt.draw_albedo(rng, mt.METAL)
    if kind < 0.45:  # street light
        h = rng.uniform(5.0, 9.0)
        p.vcyl((0.0, 0.0, h / 2), (0.09, 0.09), h / 2, mt.METAL, metal)
        arm = rng.uniform(0.8, 2.0)
        p.box((0.0, -facing * arm / 2, h - 0.1), (0.15, arm / 2, 0.08), mt.METAL, metal)
    elif kind < 0.85:  # sign post
        h = rng.uniform(2.2, 3.2)
        p.vcyl((0.0, 0.0, h / 2), (0.04, 0.04), h / 2, mt.METAL, metal)
        size = rng.uniform(0.3, 0.45)
        p.box(
            (0.0, 0.0, h + size * 0.5), (0.015, size, size), mt.SIGN, mt.draw_albedo(rng, mt.SIGN)
        )
    else:  # bollard or short post
        h = rng.uniform(0.6, 1.2)
        p.vcyl((0.0, 0.0, h / 2), (0.07, 0.07), h / 2, mt.METAL, metal)


def add_fence(
    buf: PrimitiveBuffer,
    road: RoadFrame,
    side: Side,
    z_of: Callable[[float, float], float],
    rng: np.random.Generator,
    u_range: tuple[float, float],
    lat: float,
) -> None:
    """A fence, wall or hedge line along the road (fences and hedges partly transparent)."""
    kind = rng.integers(3)
    u = u_range[0]
    while u < u_range[1]:
        length = rng.uniform(10.0, 40.0)
        uc = u + length / 2
        p = _place(buf, road, uc, lat, z_of(uc, lat))
        if kind == 0:  # metal fence
            h = rng.uniform(1.0, 2.0)
            p.box(
                (0.0, 0.0, h / 2),
                (length / 2, 0.03, h / 2),
                mt.METAL,
                mt.draw_albedo(rng, mt.METAL),
                transp=rng.uniform(0.4, 0.8),
            )
        elif kind == 1:  # wall
            h = rng.uniform(0.6, 2.5)
            p.box(
                (0.0, 0.0, h / 2 - 0.1),
                (length / 2, 0.15, h / 2 + 0.1),
                mt.CONCRETE,
                mt.draw_albedo(rng, mt.CONCRETE),
            )
        else:  # hedge
            h = rng.uniform(0.8, 2.2)
            p.box(
                (0.0, 0.0, h / 2),
                (length / 2, rng.uniform(0.3, 0.8), h / 2),
                mt.FOLIAGE,
                mt.draw_albedo(rng, mt.FOLIAGE),
                transp=rng.uniform(0.05, 0.3),
                depth=0.25,
            )
        u += length + (rng.uniform(2.0, 10.0) if rng.random() < 0.3 else 0.0)


def add_clutter(
    buf: PrimitiveBuffer, road: RoadFrame, u: float, lat: float, z: float, rng: np.random.Generator
) -> None:
    """Small things at the roadside: bins, boxes, bike stands, planters, hydrants."""
    p = _place(buf, road, u, lat, z, rng.uniform(0, math.pi))
    kind = rng.integers(4)
    if kind == 0:  # wheelie bin
        p.box((0.0, 0.0, 0.5), (0.3, 0.3, 0.5), mt.PLASTIC, mt.draw_albedo(rng, mt.PLASTIC))
    elif kind == 1:  # planter or low block
        p.box(
            (0.0, 0.0, 0.3),
            (rng.uniform(0.3, 1.0), 0.4, 0.3),
            mt.CONCRETE,
            mt.draw_albedo(rng, mt.CONCRETE),
        )
    elif kind == 2:  # hydrant / post box
        p.vcyl((0.0, 0.0, 0.45), (0.15, 0.15), 0.45, mt.METAL, mt.draw_albedo(rng, mt.METAL))
    else:  # bike stand with a parked bike frame
        p.box(
            (0.0, 0.0, 0.4), (0.9, 0.03, 0.4), mt.METAL, mt.draw_albedo(rng, mt.METAL), transp=0.5
        )


def add_backdrop(
    buf: PrimitiveBuffer,
    road: RoadFrame,
    side: Side,
    z_of: Callable[[float, float], float],
    rng: np.random.Generator,
    u_range: tuple[float, float],
) -> None:
    """A second row behind the frontage (buildings or a dense tree line) starting at
    ``side.outer_lat``: what a street's gaps open onto."""
    if rng.random() < 0.6:
        add_building_row(buf, road, side, z_of, rng, u_range, 0.0, gaps=0.1)
        return
    for u in np.arange(u_range[0], u_range[1], rng.uniform(3.0, 6.0)):
        lat = side.outer_lat + side.sign * rng.uniform(0.0, 6.0)
        add_tree(buf, road, u + rng.uniform(-1.5, 1.5), lat, z_of(u, lat), rng, scale=1.2)


def add_cross_row(
    buf: PrimitiveBuffer,
    road: RoadFrame,
    z_of: Callable[[float, float], float],
    rng: np.random.Generator,
    u_end: float,
    lat_range: tuple[float, float],
    gap: tuple[float, float],
    sign: float,
) -> None:
    """Buildings or trees across the road's line of sight at ``u_end`` (a junction or bend),
    leaving the carriageway ``gap`` open (the road goes on)."""
    trees = rng.random() < 0.35
    lat = lat_range[0]
    while lat < lat_range[1]:
        width = rng.uniform(8.0, 25.0)
        lo, hi = lat, lat + width
        lat = hi + (rng.uniform(2.0, 10.0) if rng.random() < 0.3 else 0.0)
        if hi > gap[0] and lo < gap[1]:
            continue
        mid = 0.5 * (lo + hi)
        depth = rng.uniform(8.0, 15.0)
        uc = u_end + sign * depth / 2
        if trees:
            for k in np.arange(lo, hi, rng.uniform(4.0, 8.0)):
                add_tree(buf, road, uc + rng.uniform(-3, 3), k, z_of(uc, k), rng)
            continue
        height = rng.uniform(5.0, 20.0)
        p = _place(buf, road, uc, mid, z_of(uc, mid))
        p.box(
            (0.0, 0.0, height / 2 - 0.3),
            (depth / 2, width / 2, height / 2 + 0.3),
            mt.FACADE,
            mt.draw_albedo(rng, mt.FACADE),
        )
