"""Surface materials: what a laser return off each one looks like.

A return's reflectance is the surface's albedo (drawn per object from the material's range)
times an incidence factor ``1 - k + k cos(incidence)`` (k: how glossy; asphalt hardly
depends on the angle in KITTI's scans, car paint does), times a range fade, plus a little
noise, clipped to [0, 1] and rounded to 0.01 as KITTI stores it. Some returns read exactly
0 (dark, glossy or wet spots): a per-material chance. Whether there is a return at all
depends on the material (glass often gives none), the incidence angle and the range.

Measured on real KITTI scans (the samples in ../shared/kitti-samples): reflectance does not
change with range up to about 20 m, then fades (ground points beyond 40 m mostly read 0),
so ``fade(r) = exp(-((r - r0) / L) ** 1.5)`` beyond r0 (about 20 m, L about 22 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topnet_ros.errors import ConfigError

ASPHALT, CONCRETE, GRASS, MARKING, PAINT, GLASS, TYRE, PLATE = range(8)
REFLECTOR, INTERIOR, CLOTH, SKIN, METAL, FACADE, FOLIAGE, BARK = range(8, 16)
SIGN, PLASTIC, TARP, SOIL = range(16, 20)
N_MATERIALS = 20

MATERIAL_NAMES = (
    'asphalt',
    'concrete',
    'grass',
    'marking',
    'paint',
    'glass',
    'tyre',
    'plate',
    'reflector',
    'interior',
    'cloth',
    'skin',
    'metal',
    'facade',
    'foliage',
    'bark',
    'sign',
    'plastic',
    'tarp',
    'soil',
)


@dataclass(frozen=True)
class Material:
    """How one material returns a laser pulse.

    Attributes:
        albedo: (low, high) range an object's albedo is drawn from (uniform).
        zero_chance: chance that an object of this material is so dark or glossy that all
            its returns read 0 (black or metallic paint, tinted glass).
        gloss: k of the incidence factor 1 - k + k cos(incidence) (0: matte or retro).
        point_zero: chance that a single return reads 0.
        dropout: chance of no return at normal incidence and close range.
        glancing_dropout: extra chance of no return as cos(incidence) goes to 0.
        noise: standard deviation of the reflectance noise.
    """

    albedo: tuple[float, float]
    zero_chance: float = 0.0
    gloss: float = 0.3
    point_zero: float = 0.02
    dropout: float = 0.01
    glancing_dropout: float = 0.05
    noise: float = 0.04


MATERIALS: dict[int, Material] = {
    ASPHALT: Material((0.24, 0.33), 0.0, 0.05, 0.05, 0.01, 0.03, 0.06),
    CONCRETE: Material((0.26, 0.38), 0.0, 0.1, 0.04, 0.01, 0.03, 0.06),
    GRASS: Material((0.18, 0.45), 0.0, 0.1, 0.08, 0.02, 0.05, 0.08),
    SOIL: Material((0.15, 0.30), 0.0, 0.1, 0.06, 0.02, 0.05, 0.05),
    MARKING: Material((0.45, 0.75), 0.0, 0.1, 0.02, 0.01, 0.05, 0.06),
    PAINT: Material((0.10, 0.65), 0.15, 0.7, 0.06, 0.03, 0.3, 0.05),
    GLASS: Material((0.0, 0.06), 0.7, 1.0, 0.6, 0.3, 0.3, 0.02),
    TYRE: Material((0.0, 0.08), 0.5, 0.5, 0.5, 0.05, 0.2, 0.02),
    PLATE: Material((0.85, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.03),
    REFLECTOR: Material((0.6, 1.0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.05),
    INTERIOR: Material((0.0, 0.12), 0.5, 0.5, 0.4, 0.1, 0.2, 0.02),
    CLOTH: Material((0.15, 0.60), 0.05, 0.3, 0.04, 0.02, 0.1, 0.05),
    SKIN: Material((0.25, 0.50), 0.0, 0.3, 0.02, 0.02, 0.1, 0.04),
    METAL: Material((0.10, 0.50), 0.2, 0.7, 0.1, 0.03, 0.3, 0.04),
    FACADE: Material((0.15, 0.50), 0.05, 0.3, 0.08, 0.02, 0.1, 0.06),
    FOLIAGE: Material((0.20, 0.50), 0.0, 0.1, 0.05, 0.04, 0.05, 0.08),
    BARK: Material((0.15, 0.35), 0.0, 0.3, 0.03, 0.02, 0.1, 0.04),
    SIGN: Material((0.70, 1.0), 0.0, 0.1, 0.0, 0.0, 0.05, 0.04),
    PLASTIC: Material((0.10, 0.50), 0.1, 0.4, 0.05, 0.02, 0.1, 0.04),
    TARP: Material((0.15, 0.50), 0.05, 0.3, 0.04, 0.02, 0.1, 0.04),
}


def draw_albedo(rng: np.random.Generator, material: int) -> float:
    """An object's albedo for ``material`` (0 for the dark or glossy ones)."""
    try:
        m = MATERIALS[material]
    except KeyError:
        raise ConfigError(f'unknown material id {material}') from None
    if m.zero_chance > 0 and rng.random() < m.zero_chance:
        return 0.0
    return float(rng.uniform(*m.albedo))


def _table(attr: str) -> np.ndarray:
    out = np.zeros(N_MATERIALS)
    for k, m in MATERIALS.items():
        out[k] = getattr(m, attr)
    return out


@dataclass(frozen=True)
class ReturnModel:
    """The sensor's response on top of the per-material figures (domain randomisation knobs).

    Attributes:
        fade_start_m: range up to which reflectance does not fade, m.
        fade_length_m: length of the fade beyond it, m.
        far_start_m: returns off grazing, dark surfaces weaken with range beyond this, m: an
            extra no-return chance ((range - far_start_m) / far_dropout_m) ** 2 times
            (1 - reflectance) (1 - cos(incidence)) (far ground fades, facing walls do not).
        far_dropout_m: length scale of that, m.
        dropout_scale: multiplies every material's dropout chances.
        zero_scale: multiplies every material's chance of a return reading 0.
        reflectance_gain: multiplies every reflectance before clipping.
    """

    fade_start_m: float = 20.0
    fade_length_m: float = 22.0
    far_start_m: float = 15.0
    far_dropout_m: float = 60.0
    dropout_scale: float = 1.0
    zero_scale: float = 1.0
    reflectance_gain: float = 1.0

    def apply(
        self,
        rng: np.random.Generator,
        material: np.ndarray,
        albedo: np.ndarray,
        cos_inc: np.ndarray,
        range_m: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reflectance of each hit and whether it gives a return.

        Args:
            rng: noise source.
            material: (N,) int material id of each hit.
            albedo: (N,) float64 albedo of the surface hit.
            cos_inc: (N,) float64 |cos| of the incidence angle.
            range_m: (N,) float64 distance from the sensor, m.

        Returns:
            reflectance (N,) float32 in [0, 1] rounded to 0.01; keep (N,) bool.
        """
        n = len(albedo)
        cos_inc = np.clip(cos_inc, 0.0, 1.0)
        gloss = _GLOSS[material]
        fade = np.exp(
            -((np.maximum(range_m - self.fade_start_m, 0.0) / self.fade_length_m) ** 1.5)
        )
        refl = albedo * (1.0 - gloss + gloss * cos_inc) * fade * self.reflectance_gain
        refl = refl + rng.normal(0.0, 1.0, n) * _NOISE[material] * fade * (albedo > 0)
        refl = np.clip(refl, 0.0, 1.0)
        refl[rng.random(n) < _POINT_ZERO[material] * self.zero_scale] = 0.0
        p_drop = self.dropout_scale * (
            _DROPOUT[material] + _GLANCING[material] * (1.0 - cos_inc) ** 4
        )
        far = np.maximum(range_m - self.far_start_m, 0.0) / self.far_dropout_m
        p_drop = p_drop + far**2 * (1.0 - refl) * (1.0 - cos_inc)
        keep = rng.random(n) >= p_drop
        return np.round(refl, 2).astype(np.float32), keep


# Ground and walls are patchy: repairs, stains, wet or worn spots a metre or two across.
TEXTURED = (ASPHALT, CONCRETE, GRASS, SOIL, FACADE)


def texture(
    xy: np.ndarray, seed: int, cell_m: float = 1.5, dark_share: float = 0.15
) -> np.ndarray:
    """Patchy albedo factors at world points xy (N, 2): per cell of ``cell_m`` a factor,
    dark (0.15-0.7) for ``dark_share`` of the cells, else 0.85-1.2; deterministic in seed."""
    ij = np.floor(np.asarray(xy, np.float64) / cell_m).astype(np.int64)
    h = (ij[:, 0] * 0x9E3779B1 + ij[:, 1] * 0x632BE5AB + seed * 0x2545F491) & 0xFFFFFFFF
    h = (((h >> 16) ^ h) * 0x45D9F3B) & 0xFFFFFFFF
    h = (((h >> 16) ^ h) * 0x45D9F3B) & 0xFFFFFFFF
    u = ((h >> 16) ^ h) / 4294967296.0
    dark = u < dark_share
    return np.where(
        dark,
        0.15 + 0.55 * u / max(dark_share, 1e-9),
        0.85 + 0.35 * (u - dark_share) / max(1.0 - dark_share, 1e-9),
    )


_GLOSS = _table('gloss')
_NOISE = _table('noise')
_POINT_ZERO = _table('point_zero')
_DROPOUT = _table('dropout')
_GLANCING = _table('glancing_dropout')
