"""WorldConfig: frozen, hashable, and round-trips through dict and TOML; bad values are refused by name."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labrig.errors import ConfigError
from labrig.sim.config import (
    GrooveConfig,
    LightConfig,
    OpticsConfig,
    SampleConfig,
    SensorConfig,
    SurfaceConfig,
    WorldConfig,
)
from labrig.sim.samples import PHANTOM_CONCENTRATIONS, phantom_coefficients, skin_sample


def test_default_world_has_the_paper_samples():
    cfg = WorldConfig()
    ids = cfg.sample_ids()
    for c in PHANTOM_CONCENTRATIONS:
        assert f"phantom_{c:g}" in ids
    for sid in ("skin", "white", "dark"):
        assert sid in ids
    assert cfg.sample("white").kind == "white"
    assert cfg.laser("red").wavelength_nm == 635.0


def test_toml_round_trip_is_exact():
    cfg = WorldConfig(seed=7)
    text = cfg.to_toml()
    back = WorldConfig.from_toml(text)
    assert back == cfg
    assert back.digest() == cfg.digest()
    assert hash(back) == hash(cfg)  # frozen and hashable: render caches key on it
    # the text is what the archive stores: it names the phantoms' loadings
    assert "concentration_pct = 0.15" in text


def test_dict_round_trip_and_defaults_for_missing_keys():
    cfg = WorldConfig()
    assert WorldConfig.from_dict(cfg.to_dict()) == cfg
    partial = WorldConfig.from_dict({"seed": 3, "sensor": {"width": 320, "height": 240}})
    assert partial.sensor.width == 320 and partial.sensor.bit_depth == 12 and partial.seed == 3


def test_config_is_frozen():
    cfg = WorldConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1  # type: ignore[misc]


@pytest.mark.parametrize("data, word", [
    ({"sensr": {}}, "sensr"),
    ({"sensor": {"width": 641}}, "width"),
    ({"sensor": {"bit_depth": 10}}, "bit_depth"),
    ({"sensor": {"qe": [0.5, 0.5]}}, "qe"),
    ({"sensor": {"read_noise_e": float("nan")}}, "read_noise_e"),
    ({"light": {"polarization": "S"}}, "polarization"),
    ({"analyzer": {"extinction_ratio": -1e-3}}, "extinction_ratio"),
    ({"seed": "x"}, "seed"),
    ({"samples": [{"id": "a", "kind": "glass"}]}, "kind"),
    ({"samples": [{"id": "a", "kind": "white"}, {"id": "a", "kind": "dark"}]}, "duplicate"),
])
def test_bad_values_raise_config_error_naming_them(data, word):
    with pytest.raises(ConfigError, match=word):
        WorldConfig.from_dict(data)


def test_lookups_name_what_exists():
    cfg = WorldConfig()
    with pytest.raises(ConfigError, match="phantom_0.5"):
        cfg.sample("nope")
    with pytest.raises(ConfigError, match="red"):
        cfg.laser("violet")


def test_bad_toml_text():
    with pytest.raises(ConfigError, match="TOML"):
        WorldConfig.from_toml("seed = = 3")


def test_phantom_series_scatters_less_as_loading_falls():
    # translucency rises as scattering falls: musp and the diffusion length order with the loading
    prev = None
    for c in PHANTOM_CONCENTRATIONS:  # 0.5 ... 0.05
        mua, musp = phantom_coefficients(c)
        ld = 1.0 / math.sqrt(3 * mua[1] * (mua[1] + musp[1]))  # diffusion length 1/sigma_tr (docs/physics.md §3)
        if prev is not None:
            assert musp[1] < prev[0] and ld > prev[1]
        prev = (musp[1], ld)
        assert musp[2] > musp[1] > musp[0]  # scattering falls with wavelength
        assert mua[2] > mua[0]  # the pigment tint absorbs blue most
    with pytest.raises(ConfigError):
        phantom_coefficients(-1.0)


def test_skin_coefficients_in_published_range():
    s = skin_sample()
    # Jensen et al. 2001 Skin1/Skin2 (docs/physics.md §5): musp 0.74-1.79 /mm, mua 0.013-0.48 /mm
    assert all(0.7 <= v <= 1.8 for v in s.musp)
    assert all(0.01 <= v <= 0.5 for v in s.mua)


@settings(max_examples=40, deadline=None)
@given(width=st.integers(1, 200).map(lambda v: 2 * v), height=st.integers(1, 200).map(lambda v: 2 * v),
       bits=st.sampled_from([12, 14, 16]), bayer=st.sampled_from(["RGGB", "BGGR", "GRBG", "GBRG"]),
       noise=st.floats(0, 50, allow_nan=False), pixel=st.floats(1e-3, 1.0, allow_nan=False),
       depth=st.floats(0, 1.0, allow_nan=False), seed=st.integers(0, 2**63))
def test_round_trip_property(width, height, bits, bayer, noise, pixel, depth, seed):
    groove = GrooveConfig(x_mm=0.1, y_mm=-2.0, angle_deg=33.3, length_mm=5.0, width_mm=0.3, depth_mm=depth)
    sample = SampleConfig(id="p", kind="phantom", surface=SurfaceConfig(grooves=(groove,)))
    cfg = WorldConfig(seed=seed, sensor=SensorConfig(width=width, height=height, bit_depth=bits, bayer=bayer,
                                                     read_noise_e=noise),
                      optics=OpticsConfig(pixel_mm=pixel), light=LightConfig(), samples=(sample,))
    assert WorldConfig.from_toml(cfg.to_toml()) == cfg
