"""Building the scene's primitive arrays (see raycast.py for what each type means).

Shapes are written in an object's own frame (x along its heading, y to its left, z up from
the ground under its centre) through a :class:`Placement`, which puts them into the world
frame. Every primitive carries its object index (-1 for background), a material id and an
albedo (the material's reflectance for that object, drawn by the scene).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from topnet_ros.data.sim import raycast as rc


def rotation_between(axis_from: np.ndarray, axis_to: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking unit vector ``axis_from`` to unit vector ``axis_to``."""
    a = np.asarray(axis_from, np.float64) / np.linalg.norm(axis_from)
    b = np.asarray(axis_to, np.float64) / np.linalg.norm(axis_to)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-9:
        # Opposite: turn by pi about any axis perpendicular to a.
        perp = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, perp)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of (M, 2) points (monotone chain); (K, 2)."""
    pts = sorted(set(map(tuple, np.asarray(points, np.float64).round(9))))
    if len(pts) < 3:
        return np.asarray(pts)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1])


class PrimitiveBuffer:
    """Primitives collected in Python, turned into the arrays the kernels take."""

    def __init__(self) -> None:
        self.types: list[int] = []
        self.pars: list[list[float]] = []
        self.objs: list[int] = []
        self.mats: list[int] = []
        self.albedo: list[float] = []
        self.plane_start: list[int] = []
        self.plane_count: list[int] = []
        self.planes: list[np.ndarray] = []
        self._n_planes = 0

    def __len__(self) -> int:
        return len(self.types)

    def _add(
        self,
        typ: int,
        centre: np.ndarray,
        yaw: float,
        abc: tuple[float, float, float],
        radius: float,
        obj: int,
        mat: int,
        albedo: float,
        transp: float,
        depth: float,
        planes: np.ndarray | None = None,
    ) -> None:
        row = [0.0] * rc.N_PAR
        row[rc.P_CX], row[rc.P_CY], row[rc.P_CZ] = (float(v) for v in centre)
        row[rc.P_COS], row[rc.P_SIN] = math.cos(yaw), math.sin(yaw)
        row[rc.P_A], row[rc.P_B], row[rc.P_C] = abc
        row[rc.P_TRANSP], row[rc.P_DEPTH], row[rc.P_RADIUS] = transp, depth, radius
        self.types.append(typ)
        self.pars.append(row)
        self.objs.append(obj)
        self.mats.append(mat)
        self.albedo.append(float(albedo))
        self.plane_start.append(self._n_planes)
        if planes is None:
            self.plane_count.append(0)
        else:
            self.planes.append(planes)
            self.plane_count.append(len(planes))
            self._n_planes += len(planes)

    def add_convex(
        self,
        centre: np.ndarray,
        yaw: float,
        planes: np.ndarray,
        radius: float,
        obj: int,
        mat: int,
        albedo: float,
        transp: float = 0.0,
        depth: float = 0.0,
    ) -> None:
        """A convex polytope: (K, 4) planes [nx ny nz d] (inside: n . p <= d), local frame."""
        planes = np.asarray(planes, np.float64).reshape(-1, 4)
        self._add(
            rc.PRIM_CONVEX,
            centre,
            yaw,
            (0.0, 0.0, 0.0),
            radius,
            obj,
            mat,
            albedo,
            transp,
            depth,
            planes,
        )

    def add_ellipsoid(
        self,
        centre: np.ndarray,
        yaw: float,
        semi: tuple[float, float, float],
        obj: int,
        mat: int,
        albedo: float,
        transp: float = 0.0,
        depth: float = 0.0,
    ) -> None:
        """An ellipsoid with semi-axes along local x, y, z (m)."""
        radius = max(semi[0], semi[1])
        self._add(rc.PRIM_ELLIPSOID, centre, yaw, semi, radius, obj, mat, albedo, transp, depth)

    def add_vcyl(
        self,
        centre: np.ndarray,
        yaw: float,
        radii: tuple[float, float],
        half_height: float,
        obj: int,
        mat: int,
        albedo: float,
        transp: float = 0.0,
        depth: float = 0.0,
    ) -> None:
        """A vertical elliptic cylinder: radii along local x, y and half its height (m)."""
        self._add(
            rc.PRIM_VCYL,
            centre,
            yaw,
            (radii[0], radii[1], half_height),
            max(radii),
            obj,
            mat,
            albedo,
            transp,
            depth,
        )

    def add_hcyl(
        self,
        centre: np.ndarray,
        yaw: float,
        radius: float,
        half_length: float,
        obj: int,
        mat: int,
        albedo: float,
        transp: float = 0.0,
    ) -> None:
        """A cylinder whose axis is the local y axis (a wheel across a vehicle)."""
        self._add(
            rc.PRIM_HCYL,
            centre,
            yaw,
            (radius, half_length, 0.0),
            math.hypot(radius, half_length),
            obj,
            mat,
            albedo,
            transp,
            0.0,
        )

    def arrays(self) -> SceneArrays:
        """The collected primitives as contiguous arrays."""
        n = len(self.types)
        planes = np.concatenate(self.planes) if self.planes else np.zeros((0, 4))
        return SceneArrays(
            prim_type=np.asarray(self.types, np.int32).reshape(n),
            prim_par=np.asarray(self.pars, np.float64).reshape(n, rc.N_PAR),
            prim_obj=np.asarray(self.objs, np.int32).reshape(n),
            prim_mat=np.asarray(self.mats, np.int32).reshape(n),
            prim_albedo=np.asarray(self.albedo, np.float64).reshape(n),
            plane_start=np.asarray(self.plane_start, np.int32).reshape(n),
            plane_count=np.asarray(self.plane_count, np.int32).reshape(n),
            planes=np.ascontiguousarray(planes, np.float64),
        )


@dataclass(frozen=True)
class SceneArrays:
    """Primitive arrays (P primitives, Q planes), world frame."""

    prim_type: np.ndarray  # (P,) int32
    prim_par: np.ndarray  # (P, N_PAR) float64
    prim_obj: np.ndarray  # (P,) int32, -1 background
    prim_mat: np.ndarray  # (P,) int32
    prim_albedo: np.ndarray  # (P,) float64
    plane_start: np.ndarray  # (P,) int32
    plane_count: np.ndarray  # (P,) int32
    planes: np.ndarray  # (Q, 4) float64


def box_planes(half: tuple[float, float, float], rot: np.ndarray | None = None) -> np.ndarray:
    """(6, 4) planes of a box with half extents ``half`` along the columns of ``rot``."""
    rot = np.eye(3) if rot is None else np.asarray(rot, np.float64)
    out = np.empty((6, 4))
    for i in range(3):
        out[2 * i, :3] = rot[:, i]
        out[2 * i + 1, :3] = -rot[:, i]
        out[2 * i, 3] = out[2 * i + 1, 3] = half[i]
    return out


def prism_planes(
    profile_xz: np.ndarray, half_width: float, taper_rad: float = 0.0, z_ref: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Planes of a convex side profile (x, z) extruded across y; sides may lean inwards.

    Args:
        profile_xz: (M, 2) points whose convex hull is the profile, local frame, m.
        half_width: half the extrusion width at height ``z_ref``, m.
        taper_rad: inward lean of the two sides (0: vertical), rad.
        z_ref: height at which the width is ``2 * half_width``, m.

    Returns:
        (K, 4) planes and the (H, 2) hull.
    """
    hull = convex_hull_2d(profile_xz)
    centre = hull.mean(axis=0)
    rows = []
    for i in range(len(hull)):
        p, q = hull[i], hull[(i + 1) % len(hull)]
        edge = q - p
        n = np.array([edge[1], -edge[0]])
        n /= np.linalg.norm(n)
        if np.dot(n, p - centre) < 0:
            n = -n
        rows.append([n[0], 0.0, n[1], float(np.dot(n, p))])
    ct, st = math.cos(taper_rad), math.sin(taper_rad)
    d = ct * half_width + st * z_ref
    rows.append([0.0, ct, st, d])
    rows.append([0.0, -ct, st, d])
    return np.asarray(rows), hull


@dataclass(frozen=True)
class Placement:
    """An object's frame in the world: position of its bottom centre and heading.

    Attributes:
        buf: where the primitives go.
        x, y, z: world position of the object's bottom centre, m.
        yaw: heading, rad (counter-clockwise from world +x).
        obj: object index for the primitives (-1: background).
    """

    buf: PrimitiveBuffer
    x: float
    y: float
    z: float
    yaw: float
    obj: int

    def to_world(self, local: np.ndarray | Sequence[float]) -> np.ndarray:
        """A point of the object frame in the world frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        lx, ly, lz = (float(v) for v in local)
        return np.array([self.x + c * lx - s * ly, self.y + s * lx + c * ly, self.z + lz])

    def box(
        self,
        centre: tuple[float, float, float],
        half: tuple[float, float, float],
        mat: int,
        albedo: float,
        rot: np.ndarray | None = None,
        transp: float = 0.0,
        depth: float = 0.0,
    ) -> None:
        """A box at ``centre`` (object frame) with half extents ``half`` along ``rot``."""
        rot = np.eye(3) if rot is None else rot
        corners = (
            np.array(
                [
                    [sx * half[0], sy * half[1], sz * half[2]]
                    for sx in (-1, 1)
                    for sy in (-1, 1)
                    for sz in (-1, 1)
                ]
            )
            @ rot.T
        )
        radius = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
        self.buf.add_convex(
            self.to_world(centre),
            self.yaw,
            box_planes(half, rot),
            radius,
            self.obj,
            mat,
            albedo,
            transp,
            depth,
        )

    def rod(
        self,
        p0: tuple[float, float, float],
        p1: tuple[float, float, float],
        thickness: tuple[float, float],
        mat: int,
        albedo: float,
    ) -> None:
        """A square-section bar from ``p0`` to ``p1`` (object frame): limbs, frame tubes."""
        a = np.asarray(p0, np.float64)
        b = np.asarray(p1, np.float64)
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < 1e-6:
            return
        rot = rotation_between(np.array([0.0, 0.0, 1.0]), axis / length)
        # Keep the bar's first cross axis horizontal where possible (limbs face forward).
        self.box(
            tuple((a + b) / 2.0),
            (thickness[0] / 2, thickness[1] / 2, length / 2),
            mat,
            albedo,
            rot,
        )

    def prism(
        self,
        profile_xz: np.ndarray,
        half_width: float,
        mat: int,
        albedo: float,
        taper_rad: float = 0.0,
        y: float = 0.0,
        transp: float = 0.0,
    ) -> None:
        """A side profile (object-frame x, z points) extruded across y, centred at ``y``."""
        profile_xz = np.asarray(profile_xz, np.float64)
        centre_x = 0.5 * (profile_xz[:, 0].min() + profile_xz[:, 0].max())
        centre_z = 0.5 * (profile_xz[:, 1].min() + profile_xz[:, 1].max())
        local = profile_xz - np.array([centre_x, centre_z])
        z_low = float(local[:, 1].min())
        planes, hull = prism_planes(local, half_width, taper_rad, z_low)
        radius = float(np.max(np.hypot(np.abs(hull[:, 0]), half_width)))
        self.buf.add_convex(
            self.to_world((centre_x, y, centre_z)),
            self.yaw,
            planes,
            radius,
            self.obj,
            mat,
            albedo,
            transp,
        )

    def ellipsoid(
        self,
        centre: tuple[float, float, float],
        semi: tuple[float, float, float],
        mat: int,
        albedo: float,
        transp: float = 0.0,
        depth: float = 0.0,
    ) -> None:
        """An ellipsoid at ``centre`` (object frame), semi-axes along the object's axes."""
        self.buf.add_ellipsoid(
            self.to_world(centre), self.yaw, semi, self.obj, mat, albedo, transp, depth
        )

    def vcyl(
        self,
        centre: tuple[float, float, float],
        radii: tuple[float, float],
        half_height: float,
        mat: int,
        albedo: float,
        transp: float = 0.0,
        depth: float = 0.0,
    ) -> None:
        """A vertical (elliptic) cylinder centred at ``centre`` (object frame)."""
        self.buf.add_vcyl(
            self.to_world(centre),
            self.yaw,
            radii,
            half_height,
            self.obj,
            mat,
            albedo,
            transp,
            depth,
        )

    def wheel(
        self,
        centre: tuple[float, float, float],
        radius: float,
        half_width: float,
        mat: int,
        albedo: float,
        transp: float = 0.0,
    ) -> None:
        """A wheel (cylinder across the object's y axis) centred at ``centre``."""
        self.buf.add_hcyl(
            self.to_world(centre), self.yaw, radius, half_width, self.obj, mat, albedo, transp
        )
