"""Surface materials: what a laser return off each one looks like.

A return's reflectance is the surface's albedo (drawn per object from the material's range)
shaped by the incidence angle, plus a little noise, clipped to [0, 1] and rounded to 0.01 as
KITTI stores it. Whether there is a return at all depends on the material (glass and glossy
dark paint often give none), on the incidence angle and on the range.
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
    'asphalt', 'concrete', 'grass', 'marking', 'paint', 'glass', 'tyre', 'plate',
    'reflector', 'interior', 'cloth', 'skin', 'metal', 'facade', 'foliage', 'bark',
    'sign', 'plastic', 'tarp', 'soil',
)  # fmt: skip


@dataclass(frozen=True)
class Material:
    """How one material returns a laser pulse.

    Attributes:
        albedo: (low, high) range an object's albedo is drawn from (uniform).
        zero_chance: chance that an object of this material is so dark or glossy that its
            returns read 0 (black or metallic paint, tinted glass).
        incidence_power: reflectance falls as cos(incidence) ** power (0: retro-reflective).
        dropout: chance of no return at normal incidence and close range.
        glancing_dropout: extra chance of no return as cos(incidence) goes to 0.
        noise: standard deviation of the reflectance noise.
    """

    albedo: tuple[float, float]
    zero_chance: float = 0.0
    incidence_power: float = 0.5
    dropout: float = 0.01
    glancing_dropout: float = 0.1
    noise: float = 0.02


MATERIALS: dict[int, Material] = {
    ASPHALT: Material((0.18, 0.34), 0.02, 0.3, 0.01, 0.15, 0.03),
    CONCRETE: Material((0.22, 0.40), 0.0, 0.4, 0.01, 0.1, 0.03),
    GRASS: Material((0.15, 0.40), 0.0, 0.3, 0.02, 0.1, 0.05),
    SOIL: Material((0.15, 0.30), 0.0, 0.3, 0.02, 0.1, 0.04),
    MARKING: Material((0.45, 0.80), 0.0, 0.2, 0.01, 0.1, 0.05),
    PAINT: Material((0.02, 0.45), 0.35, 0.8, 0.06, 0.4, 0.03),
    GLASS: Material((0.0, 0.08), 0.6, 1.0, 0.45, 0.4, 0.02),
    TYRE: Material((0.0, 0.08), 0.5, 0.5, 0.1, 0.3, 0.02),
    PLATE: Material((0.85, 1.0), 0.0, 0.0, 0.0, 0.0, 0.03),
    REFLECTOR: Material((0.6, 1.0), 0.0, 0.0, 0.0, 0.0, 0.05),
    INTERIOR: Material((0.0, 0.12), 0.4, 0.5, 0.15, 0.2, 0.02),
    CLOTH: Material((0.12, 0.60), 0.05, 0.4, 0.02, 0.2, 0.04),
    SKIN: Material((0.25, 0.50), 0.0, 0.4, 0.02, 0.2, 0.03),
    METAL: Material((0.10, 0.45), 0.2, 0.7, 0.05, 0.3, 0.03),
    FACADE: Material((0.12, 0.45), 0.03, 0.4, 0.02, 0.2, 0.04),
    FOLIAGE: Material((0.10, 0.35), 0.0, 0.2, 0.05, 0.05, 0.06),
    BARK: Material((0.12, 0.30), 0.0, 0.4, 0.02, 0.2, 0.03),
    SIGN: Material((0.70, 1.0), 0.0, 0.1, 0.0, 0.1, 0.04),
    PLASTIC: Material((0.10, 0.45), 0.1, 0.5, 0.02, 0.2, 0.03),
    TARP: Material((0.15, 0.50), 0.05, 0.4, 0.02, 0.2, 0.03),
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
    """Scales applied on top of the per-material figures (domain randomisation knobs).

    Attributes:
        dropout_scale: multiplies every material's dropout chances.
        range_dropout_m: returns fade out with range: extra no-return chance
            (range / range_dropout_m) ** 4 times (1 - reflectance) (inf: none).
        reflectance_gain: multiplies every reflectance before clipping.
    """

    dropout_scale: float = 1.0
    range_dropout_m: float = 120.0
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
        power = _POWER[material]
        cos_inc = np.clip(cos_inc, 1e-3, 1.0)
        refl = albedo * cos_inc**power * self.reflectance_gain
        refl = refl + rng.normal(0.0, 1.0, len(refl)) * _NOISE[material] * (albedo > 0)
        refl = np.clip(refl, 0.0, 1.0)
        p_drop = self.dropout_scale * (
            _DROPOUT[material] + _GLANCING[material] * (1.0 - cos_inc) ** 4
        )
        if np.isfinite(self.range_dropout_m):
            p_drop = p_drop + (range_m / self.range_dropout_m) ** 4 * (1.0 - refl)
        keep = rng.random(len(refl)) >= p_drop
        return np.round(refl, 2).astype(np.float32), keep


_POWER = _table('incidence_power')
_NOISE = _table('noise')
_DROPOUT = _table('dropout')
_GLANCING = _table('glancing_dropout')
