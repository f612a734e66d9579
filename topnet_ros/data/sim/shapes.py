"""Shapes of the labelled object classes, built inside their label box.

Each builder takes a :class:`Placement` (object frame: x forward along the heading, y left,
z up from the box bottom) and the box's length, width and height (m), and adds primitives
that stay inside ``[-l/2, l/2] x [-w/2, w/2] x [0, h]``: a labelled box then holds every
point on its object, as a KITTI label does.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from topnet_ros.data.sim import materials as mt
from topnet_ros.data.sim.primitives import Placement

# Keep every part this far inside the label box (range noise and rounding stay inside too).
_INSET = 0.01


def _albedos(rng: np.random.Generator, *materials: int) -> list[float]:
    return [mt.draw_albedo(rng, m) for m in materials]


def _wheels(
    p: Placement,
    axles_x: list[float],
    radius: float,
    half_width: float,
    track_half: float,
    albedo: float,
) -> None:
    for ax in axles_x:
        for side in (-1.0, 1.0):
            p.wheel((ax, side * track_half, radius), radius, half_width, mt.TYRE, albedo)


def build_car(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """A passenger car: rounded body, tapered glass cabin with a roof, wheels, plates."""
    paint, glass, tyre, interior = _albedos(rng, mt.PAINT, mt.GLASS, mt.TYRE, mt.INTERIOR)
    hl, hw = l / 2 - _INSET, w / 2 - _INSET
    clearance = rng.uniform(0.14, 0.2)
    r = float(np.clip(0.21 * h, 0.27, 0.36))
    belt = h * rng.uniform(0.56, 0.63)
    hood = belt - rng.uniform(0.02, 0.1)
    nose = rng.uniform(0.15, 0.3)
    body = np.array(
        [
            [-hl + 0.12, clearance],
            [hl - nose * 0.8, clearance],
            [hl, clearance + 0.22],
            [hl, hood - 0.18],
            [hl - nose, hood],
            [hl - 1.0, belt],
            [-hl + 0.25, belt],
            [-hl, belt - 0.12],
            [-hl, clearance + 0.18],
        ]
    )
    p.prism(body, hw, mt.PAINT, paint)
    # Cabin: windscreen and rear window lean in, the sides lean in by ~10 degrees.
    top = h - _INSET
    rise = top - belt
    front_base = hl - rng.uniform(0.95, 1.25)
    rear_base = -hl + rng.uniform(0.2, 0.5)
    front_top = front_base - rise * rng.uniform(1.3, 1.8)
    rear_top = rear_base + rise * rng.uniform(0.4, 1.2)
    if front_top - rear_top < 0.8:
        mid = 0.5 * (front_top + rear_top)
        front_top, rear_top = mid + 0.4, mid - 0.4
    taper = math.radians(rng.uniform(6.0, 14.0))
    cab_hw = hw - 0.04
    cabin = np.array([[rear_base, belt], [front_base, belt], [front_top, top], [rear_top, top]])
    p.prism(cabin, cab_hw, mt.GLASS, glass, taper, transp=0.35)
    roof_hw = cab_hw - math.tan(taper) * rise - 0.005
    p.box(
        (0.5 * (front_top + rear_top), 0.0, top - 0.03),
        (0.5 * (front_top - rear_top) + 0.02, roof_hw, 0.03),
        mt.PAINT,
        paint,
    )
    # Seats and dashboard behind the glass.
    p.box(
        (0.5 * (front_base + rear_base), 0.0, belt + 0.15),
        (0.5 * (front_base - rear_base) - 0.2, cab_hw - 0.15, 0.2),
        mt.INTERIOR,
        interior,
    )
    axle_f = hl - rng.uniform(0.75, 0.95)
    axle_r = -hl + rng.uniform(0.65, 0.9)
    _wheels(p, [axle_f, axle_r], r, 0.1, hw - 0.11, tyre)
    _plates_and_lights(p, hl, hw, clearance + 0.22, rng)


def _plates_and_lights(
    p: Placement, hl: float, hw: float, z_plate: float, rng: np.random.Generator
) -> None:
    """Licence plates front and back, rear reflectors: the bright returns of a vehicle."""
    plate, refl = _albedos(rng, mt.PLATE, mt.REFLECTOR)
    for sign in (-1.0, 1.0):
        p.box((sign * (hl - 0.006), 0.0, z_plate + 0.06), (0.006, 0.26, 0.06), mt.PLATE, plate)
    for side in (-1.0, 1.0):
        p.box(
            (-hl + 0.006, side * (hw - 0.15), z_plate + 0.2),
            (0.006, 0.12, 0.06),
            mt.REFLECTOR,
            refl,
        )


def build_van(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """A van: tall box body with a short sloped nose, windscreen, side glass up front."""
    paint, glass, tyre = _albedos(rng, mt.PAINT, mt.GLASS, mt.TYRE)
    hl, hw = l / 2 - _INSET, w / 2 - _INSET
    clearance = rng.uniform(0.16, 0.24)
    r = float(np.clip(0.16 * h, 0.3, 0.38))
    top = h - _INSET
    belt = h * rng.uniform(0.45, 0.55)
    nose = rng.uniform(0.5, 0.9)
    lower = np.array(
        [
            [-hl, clearance],
            [hl - 0.2, clearance],
            [hl, clearance + 0.3],
            [hl, belt - 0.1],
            [hl - nose * 0.6, belt],
            [-hl, belt],
        ]
    )
    p.prism(lower, hw, mt.PAINT, paint)
    screen_x = hl - nose
    cab_len = rng.uniform(1.2, 1.6)
    front = np.array(
        [
            [screen_x - cab_len, belt],
            [screen_x, belt],
            [screen_x - (top - belt) * 0.6, top],
            [screen_x - cab_len, top],
        ]
    )
    p.prism(front, hw - 0.02, mt.GLASS, glass, math.radians(3.0), transp=0.3)
    rear = np.array(
        [[-hl, belt], [screen_x - cab_len, belt], [screen_x - cab_len, top], [-hl, top]]
    )
    p.prism(rear, hw - 0.02, mt.PAINT, paint, math.radians(2.0))
    _wheels(p, [hl - rng.uniform(0.8, 1.0), -hl + rng.uniform(0.8, 1.1)], r, 0.11, hw - 0.12, tyre)
    _plates_and_lights(p, hl, hw, clearance + 0.25, rng)


def build_truck(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """A lorry: cab with windscreen, chassis, cargo box or tank, two or three axles."""
    paint, glass, tyre, tarp, metal = _albedos(rng, mt.PAINT, mt.GLASS, mt.TYRE, mt.TARP, mt.METAL)
    hl, hw = l / 2 - _INSET, w / 2 - _INSET
    top = h - _INSET
    r = float(np.clip(0.15 * h, 0.45, 0.55))
    cab_len = rng.uniform(1.8, 2.4)
    cab_top = min(top, rng.uniform(2.7, 3.3))
    cab_x0 = hl - cab_len
    cab = np.array(
        [[cab_x0, 0.5], [hl, 0.5], [hl, cab_top * 0.55], [hl - 0.25, cab_top], [cab_x0, cab_top]]
    )
    p.prism(cab, hw - 0.02, mt.PAINT, paint)
    p.box(
        (hl - 0.006 - 0.12, 0.0, cab_top * 0.72),
        (0.1, hw - 0.2, cab_top * 0.14),
        mt.GLASS,
        glass,
        transp=0.2,
    )
    cargo_x1 = cab_x0 - rng.uniform(0.15, 0.4)
    p.box((0.5 * (cargo_x1 - hl), 0.0, 0.8), (0.5 * (cargo_x1 + hl), 0.45, 0.15), mt.METAL, metal)
    bed = rng.uniform(1.0, 1.3)
    p.box(
        (0.5 * (cargo_x1 - hl), 0.0, 0.5 * (bed + top)),
        (0.5 * (cargo_x1 + hl), hw, 0.5 * (top - bed)),
        mt.TARP,
        tarp,
    )
    axles = [hl - 0.9 * cab_len * 0.7, -hl + 1.2]
    if l > 8.5:
        axles.append(-hl + 1.2 + 2 * r + 0.1)
    _wheels(p, axles, r, 0.2, hw - 0.22, tyre)
    _plates_and_lights(p, hl, hw, 0.5, rng)


def build_tram(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """A tram: long body in articulated sections, window band, roof, bogies."""
    paint, glass, metal = _albedos(rng, mt.PAINT, mt.GLASS, mt.METAL)
    hl, hw = l / 2 - _INSET, w / 2 - _INSET
    top = h - _INSET
    n_sec = max(1, int(round(l / rng.uniform(8.0, 12.0))))
    sec_len = 2 * hl / n_sec
    low, win_lo, win_hi = 0.4, h * 0.42, h * 0.82
    for k in range(n_sec):
        x0 = -hl + k * sec_len + (0.15 if k else 0.0)
        x1 = -hl + (k + 1) * sec_len - (0.15 if k < n_sec - 1 else 0.0)
        chamf0 = 0.6 if k == 0 else 0.0
        chamf1 = 0.6 if k == n_sec - 1 else 0.0
        body = np.array(
            [[x0 + chamf0 * 0.3, low], [x1 - chamf1 * 0.3, low], [x1, win_lo], [x0, win_lo]]
        )
        p.prism(body, hw, mt.PAINT, paint)
        band = np.array(
            [[x0, win_lo], [x1, win_lo], [x1 - chamf1 * 0.5, win_hi], [x0 + chamf0 * 0.5, win_hi]]
        )
        p.prism(band, hw - 0.02, mt.GLASS, glass, transp=0.3)
        roof = np.array(
            [
                [x0 + chamf0 * 0.5, win_hi],
                [x1 - chamf1 * 0.5, win_hi],
                [x1 - chamf1, top],
                [x0 + chamf0, top],
            ]
        )
        p.prism(roof, hw - 0.05, mt.PAINT, paint, math.radians(8.0))
        p.box(
            (0.5 * (x0 + x1), 0.0, low * 0.5),
            (min(1.2, 0.4 * sec_len), hw - 0.3, low * 0.45),
            mt.METAL,
            metal,
        )


def build_misc(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """KITTI's Misc: a trailer, a container or a cart."""
    kind = rng.integers(3)
    a, metal, tyre = _albedos(rng, mt.TARP, mt.METAL, mt.TYRE)
    hl, hw = l / 2 - _INSET, w / 2 - _INSET
    top = h - _INSET
    if kind == 0 and l > 1.8:  # trailer with a drawbar
        bar = min(1.0, 0.3 * l)
        p.box(
            (-bar / 2, 0.0, 0.5 * (0.4 + top)), (hl - bar / 2, hw, 0.5 * (top - 0.4)), mt.TARP, a
        )
        p.rod((hl - bar, 0.0, 0.45), (hl - 0.12, 0.0, 0.4), (0.08, 0.08), mt.METAL, metal)
        p.box((hl - 0.08, 0.0, 0.4), (0.07, 0.06, 0.06), mt.METAL, metal)  # the coupling
        r = min(0.3, 0.2)
        p.wheel((-bar / 2, hw - 0.08, r), r, 0.07, mt.TYRE, tyre)
        p.wheel((-bar / 2, -hw + 0.08, r), r, 0.07, mt.TYRE, tyre)
    elif kind == 1:  # container or skip with a sloped side
        prof = np.array([[-hl, 0.0], [hl, 0.0], [hl, top * 0.8], [hl - 0.3 * hl, top], [-hl, top]])
        p.prism(prof, hw, mt.METAL, metal)
    else:  # a cart or stack: box on a smaller base
        p.box((0.0, 0.0, 0.1), (hl * 0.8, hw * 0.8, 0.1 - 0.005), mt.METAL, metal)
        p.box((0.0, 0.0, 0.5 * (0.2 + top)), (hl, hw, 0.5 * (top - 0.2)), mt.PLASTIC, a)


def _person(
    p: Placement, l: float, w: float, h: float, rng: np.random.Generator, phase: float
) -> None:
    """A standing or walking person (phase: stride, -1..1) filling a box l x w x h."""
    cloth, cloth2, skin = _albedos(rng, mt.CLOTH, mt.CLOTH, mt.SKIN)
    top = h - _INSET
    head_r = 0.11 * h / 1.75
    hip_z = 0.52 * h
    shoulder_z = 0.82 * h
    leg_len = hip_z - 0.04
    # The front of a shoe reaches 0.16 m past the ankle: keep it inside the box.
    max_reach = max(0.0, l / 2 - 0.2)
    stride = phase * min(0.45, math.asin(min(1.0, max_reach / leg_len)))
    for side, sgn in ((-1.0, 1.0), (1.0, -1.0)):
        hip = np.array([0.0, side * 0.09, hip_z])
        foot = hip + leg_len * np.array([sgn * math.sin(stride), 0.0, -math.cos(stride)])
        foot[2] = max(foot[2], 0.06)
        p.rod(tuple(hip), tuple(foot), (0.16, 0.15), mt.CLOTH, cloth2)
        p.box((foot[0] + 0.04, foot[1], 0.04), (0.12, 0.05, 0.04 - 0.005), mt.CLOTH, cloth2)
    # Torso with clothes: about 0.42 m across the shoulders, 0.28 m deep.
    p.vcyl(
        (0.0, 0.0, 0.5 * (hip_z + shoulder_z)),
        (0.14, min(0.21, w / 2 - 0.05)),
        0.5 * (shoulder_z - hip_z) + 0.02,
        mt.CLOTH,
        cloth,
    )
    arm_len = 0.36 * h
    arm_y = min(w / 2 - 0.07, 0.23)
    for side, sgn in ((-1.0, -1.0), (1.0, 1.0)):
        sh = np.array([0.0, side * arm_y, shoulder_z - 0.03])
        swing = sgn * stride * 0.8
        hand = sh + arm_len * np.array([math.sin(swing), 0.0, -math.cos(swing)])
        p.rod(tuple(sh), tuple(hand), (0.1, 0.1), mt.CLOTH, cloth)
    p.ellipsoid((0.0, 0.0, shoulder_z + 0.04), (0.07, 0.07, 0.06), mt.SKIN, skin)
    p.ellipsoid((0.0, 0.0, top - head_r), (head_r * 0.9, head_r * 0.8, head_r), mt.SKIN, skin)
    if rng.random() < 0.35:  # a backpack or bag
        back = min(0.2, l / 2 - _INSET - 0.09)
        p.box((-back, 0.0, 0.5 * (hip_z + shoulder_z)), (0.08, 0.15, 0.2), mt.CLOTH, cloth2)


def build_pedestrian(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """A pedestrian in mid-stride (or standing): KITTI's box length is the stride."""
    if l >= 0.7:
        phase = float(rng.choice([-1.0, 1.0]))
    else:
        phase = 0.0 if rng.random() < 0.4 else rng.uniform(-1.0, 1.0)
    _person(p, l, w, h, rng, phase)


def build_person_sitting(
    p: Placement, l: float, w: float, h: float, rng: np.random.Generator
) -> None:
    """A seated person on a stool or chair (the seat is part of the object)."""
    cloth, cloth2, skin, seat = _albedos(rng, mt.CLOTH, mt.CLOTH, mt.SKIN, mt.PLASTIC)
    hl = l / 2 - _INSET
    top = h - _INSET
    seat_z = min(0.48, 0.38 * h)
    back_x = -hl + 0.06
    p.box((back_x + 0.2, 0.0, seat_z / 2), (0.2, 0.2, seat_z / 2 - 0.005), mt.PLASTIC, seat)
    hip = (back_x + 0.15, 0.0, seat_z + 0.08)
    knee_x = min(hl - 0.08, hip[0] + 0.42)
    for side in (-1.0, 1.0):
        p.rod(
            (hip[0], side * 0.1, hip[2]),
            (knee_x, side * 0.1, hip[2]),
            (0.14, 0.14),
            mt.CLOTH,
            cloth2,
        )
        # Feet forward: the shin leans out to the front of the box.
        p.rod(
            (knee_x, side * 0.1, hip[2]),
            (hl - 0.07, side * 0.1, 0.05),
            (0.11, 0.11),
            mt.CLOTH,
            cloth2,
        )
    head_r = 0.1
    shoulder_z = top - 2 * head_r - 0.06
    p.vcyl(
        (hip[0], 0.0, 0.5 * (hip[2] + shoulder_z)),
        (0.12, 0.18),
        0.5 * (shoulder_z - hip[2]),
        mt.CLOTH,
        cloth,
    )
    arm_y = min(0.22, w / 2 - 0.07)
    for side in (-1.0, 1.0):
        p.rod(
            (hip[0], side * arm_y, shoulder_z - 0.03),
            (min(hip[0] + 0.3, hl - 0.06), side * arm_y, hip[2] + 0.12),
            (0.08, 0.08),
            mt.CLOTH,
            cloth,
        )
    p.ellipsoid(
        (hip[0] + 0.02, 0.0, top - head_r), (head_r * 0.9, head_r * 0.8, head_r), mt.SKIN, skin
    )


def build_cyclist(p: Placement, l: float, w: float, h: float, rng: np.random.Generator) -> None:
    """A rider on a bicycle: spoked wheels, frame tubes, handlebar, rider leaning forward."""
    tyre, metal, cloth, cloth2, skin = _albedos(
        rng, mt.TYRE, mt.METAL, mt.CLOTH, mt.CLOTH, mt.SKIN
    )
    hl, hw = l / 2 - _INSET, w / 2 - _INSET
    top = h - _INSET
    r = min(0.35, 0.2 * l)
    ax_f, ax_r = hl - r, -hl + r
    for ax in (ax_f, ax_r):
        # Tyre, rim, spokes and air: half the rays pass through the wheel disc.
        p.wheel((ax, 0.0, r), r, 0.025, mt.TYRE, tyre, transp=0.5)
    if rng.random() < 0.35:  # a bag on the rear rack
        p.box((ax_r, 0.0, r + 0.33), (0.18, min(0.15, hw - 0.01), 0.12), mt.CLOTH, cloth2)
    bb = (ax_r + 0.42 * (ax_f - ax_r), 0.0, 0.3)
    head = (ax_f - 0.12, 0.0, r + 0.42)
    seat = (bb[0] - 0.12, 0.0, r + 0.5)
    t = (0.04, 0.04)
    p.rod(bb, head, t, mt.METAL, metal)
    p.rod(bb, seat, t, mt.METAL, metal)
    p.rod(seat, head, t, mt.METAL, metal)
    p.rod(bb, (ax_r, 0.0, r), t, mt.METAL, metal)
    p.rod(seat, (ax_r, 0.0, r), t, mt.METAL, metal)
    p.rod(head, (ax_f, 0.0, r), t, mt.METAL, metal)
    bar_z = head[2] + 0.12
    bar_y = min(hw - 0.02, 0.3)
    p.rod((head[0], -bar_y, bar_z), (head[0], bar_y, bar_z), (0.03, 0.03), mt.METAL, metal)
    # Rider.
    hip = np.array([seat[0], 0.0, seat[2] + 0.08])
    head_r = 0.11
    lean = math.radians(rng.uniform(5.0, 35.0))  # city bikes: fairly upright
    # The head at the top of the box, the torso leaning forward from the saddle up to it.
    shoulder_z = top - 2 * head_r - 0.07
    rise = max(0.2, shoulder_z - hip[2])
    shoulder = hip + np.array([rise * math.tan(lean), 0.0, rise])
    p.rod(tuple(hip), tuple(shoulder), (0.26, min(0.4, 2 * hw - 0.02)), mt.CLOTH, cloth)
    if rng.random() < 0.4:  # a backpack
        mid = 0.5 * (hip + shoulder)
        back = mid + 0.18 * np.array([-math.cos(lean), 0.0, math.sin(lean)])
        p.box(tuple(back), (0.07, min(0.15, hw - 0.01), 0.17), mt.CLOTH, cloth2)
    head_c = np.array([shoulder[0] + 0.07, 0.0, top - head_r])
    p.ellipsoid(tuple(head_c), (head_r * 0.9, head_r * 0.8, head_r), mt.SKIN, skin)
    crank = rng.uniform(0.0, 2.0 * math.pi)
    for side, ph in ((-1.0, 0.0), (1.0, math.pi)):
        pedal = np.array(
            [bb[0] + 0.17 * math.cos(crank + ph), side * 0.12, bb[2] + 0.17 * math.sin(crank + ph)]
        )
        h_ = np.array([hip[0], side * 0.1, hip[2]])
        knee = _knee(h_, pedal, 0.44, 0.44)
        p.rod(tuple(h_), tuple(knee), (0.15, 0.15), mt.CLOTH, cloth2)
        p.rod(tuple(knee), tuple(pedal), (0.12, 0.12), mt.CLOTH, cloth2)
        sh_y = min(0.2, hw - 0.06)
        p.rod(
            (shoulder[0], side * sh_y, shoulder[2] - 0.03),
            (head[0], side * min(bar_y - 0.04, sh_y), bar_z),
            (0.1, 0.1),
            mt.CLOTH,
            cloth,
        )


def _knee(hip: np.ndarray, foot: np.ndarray, thigh: float, shin: float) -> np.ndarray:
    """Knee position of a leg from hip to foot in its vertical plane, bending forward."""
    d = foot - hip
    dist = float(np.linalg.norm(d))
    dist = min(dist, thigh + shin - 1e-3)
    a = (thigh**2 - shin**2 + dist**2) / (2 * dist)
    hgt = math.sqrt(max(thigh**2 - a**2, 0.0))
    u = d / max(np.linalg.norm(d), 1e-9)
    # Perpendicular in the x-z plane pointing forward-up.
    perp = np.array([-u[2], 0.0, u[0]])
    if perp[0] < 0:
        perp = -perp
    return hip + a * u + hgt * perp


BUILDERS: dict[str, Callable[[Placement, float, float, float, np.random.Generator], None]] = {
    'Car': build_car,
    'Van': build_van,
    'Truck': build_truck,
    'Pedestrian': build_pedestrian,
    'Person_sitting': build_person_sitting,
    'Cyclist': build_cyclist,
    'Tram': build_tram,
    'Misc': build_misc,
}
