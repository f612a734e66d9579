"""The simulated return model: reflectance by material, angle and range; dropouts; texture."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topnet_ros.data.sim import materials as mt
from topnet_ros.data.simulate import Randomisation, SimConfig, simulate_frame


def _apply(
    model: mt.ReturnModel,
    material: int,
    albedo: float,
    cos_inc: float,
    range_m: float,
    n: int = 20000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    return model.apply(
        np.random.default_rng(seed),
        np.full(n, material),
        np.full(n, albedo),
        np.full(n, cos_inc),
        np.full(n, range_m),
    )


def test_reflectance_is_flat_with_range_then_fades_as_measured() -> None:
    model = mt.ReturnModel(fade_start_m=20.0, fade_length_m=22.0, zero_scale=0.0)
    near, _ = _apply(model, mt.CONCRETE, 0.3, 0.9, 5.0)
    mid, _ = _apply(model, mt.CONCRETE, 0.3, 0.9, 19.0)
    far, _ = _apply(model, mt.CONCRETE, 0.3, 0.9, 50.0)
    assert near.mean() == pytest.approx(mid.mean(), abs=0.005)
    # fade(50 m) = exp(-((50 - 20) / 22) ** 1.5), the incidence factor 1 - 0.1 + 0.1 * 0.9.
    expected = 0.3 * 0.99 * math.exp(-((30.0 / 22.0) ** 1.5))
    assert far.mean() == pytest.approx(expected, abs=0.005)


def test_plates_are_bright_glass_and_tyres_dark() -> None:
    model = mt.ReturnModel()
    plate, keep_plate = _apply(model, mt.PLATE, 0.9, 0.3, 10.0)
    glass, keep_glass = _apply(model, mt.GLASS, 0.04, 0.9, 10.0)
    tyre, _ = _apply(model, mt.TYRE, 0.04, 0.9, 10.0)
    assert np.median(plate) > 0.85 and keep_plate.mean() > 0.99  # retro-reflective
    assert np.median(glass) < 0.05 and np.median(tyre) < 0.06
    assert keep_glass.mean() < 0.75  # glass often gives no return
    # Values as KITTI stores them: [0, 1], 0.01 steps.
    for r in (plate, glass, tyre):
        assert r.min() >= 0 and r.max() <= 1
        np.testing.assert_allclose(r * 100, np.round(r * 100), atol=1e-3)


def test_glossy_paint_depends_on_the_angle_matte_asphalt_hardly() -> None:
    model = mt.ReturnModel(zero_scale=0.0)
    paint_n, _ = _apply(model, mt.PAINT, 0.4, 1.0, 10.0)
    paint_g, _ = _apply(model, mt.PAINT, 0.4, 0.2, 10.0)
    road_n, _ = _apply(model, mt.ASPHALT, 0.3, 1.0, 10.0)
    road_g, _ = _apply(model, mt.ASPHALT, 0.3, 0.2, 10.0)
    assert paint_g.mean() / paint_n.mean() == pytest.approx(1 - 0.7 + 0.7 * 0.2, abs=0.02)
    assert road_g.mean() / road_n.mean() > 0.95


def test_far_grazing_returns_drop_out_facing_ones_do_not() -> None:
    model = mt.ReturnModel(dropout_scale=0.0)
    _, grazing = _apply(model, mt.ASPHALT, 0.3, 0.05, 60.0)
    _, facing = _apply(model, mt.FACADE, 0.3, 1.0, 60.0)
    _, near = _apply(model, mt.ASPHALT, 0.3, 0.05, 10.0)
    assert near.mean() == 1.0 and facing.mean() == 1.0
    # ((60 - 15) / 60) ** 2 * (1 - reflectance) * (1 - 0.05): about 0.5 lost.
    assert 0.3 < 1 - grazing.mean() < 0.6


def test_texture_is_patchy_and_deterministic() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-50, 50, (50000, 2))
    t1 = mt.texture(xy, 3)
    np.testing.assert_array_equal(t1, mt.texture(xy, 3))
    assert np.mean(t1 < 0.75) == pytest.approx(0.15, abs=0.02)
    assert t1.min() >= 0.15 and t1.max() <= 1.2
    # Constant within a cell: points 1 cm apart mostly share a factor.
    near = mt.texture(xy + 0.01, 3)
    assert np.mean(near == t1) > 0.97
    assert np.any(mt.texture(xy, 4) != t1)


def test_frames_draw_their_sensor_response_within_the_ranges() -> None:
    rand = Randomisation()
    base = mt.ReturnModel()
    drawn = [rand.returns(np.random.default_rng(s), base) for s in range(50)]
    gains = np.array([d.reflectance_gain for d in drawn])
    assert gains.min() >= 0.92 and gains.max() <= 1.08 and gains.std() > 0.02
    fades = np.array([d.fade_start_m for d in drawn])
    assert fades.min() >= 17.0 and fades.max() <= 23.0
    # Off: every frame uses the base model; on: two frames differ in their response.
    plain = SimConfig(randomise=None)
    a = simulate_frame(3, 0, plain)
    b = simulate_frame(3, 0)
    np.testing.assert_array_equal(a.labels.scene_index, b.labels.scene_index)
    assert not np.array_equal(a.points[:, 3], b.points[:, 3])


def test_unknown_material_is_refused() -> None:
    from topnet_ros.errors import ConfigError

    with pytest.raises(ConfigError, match='material id 99'):
        mt.draw_albedo(np.random.default_rng(0), 99)
