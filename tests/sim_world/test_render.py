"""The renderer against independent truths: Malus's law, the PSF model, shadows, symmetric convolution."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from labrig.analysis.psf_models import get_model, transfer_grid
from labrig.errors import ConfigError
from labrig.sim import render
from labrig.sim.config import AnalyzerConfig, LightConfig, SensorConfig, SurfaceConfig, WorldConfig
from labrig.sim.render import (
    Scene,
    beckmann,
    blur,
    dct_transfer,
    expected_frame,
    fresnel_rp,
    regenerate,
    render_frame,
)
from labrig.sim.samples import pigment_maps
from labrig.sim.world import World

OFFSET = 12.3


def small_world(**sensor) -> World:
    s = {"width": 256, "height": 192, "vignetting": 0.0}
    s.update(sensor)
    return World(WorldConfig(sensor=SensorConfig(**s)))


# -- physics helpers against closed forms -----------------------------------------------------------------
def test_fresnel_p_limits():
    n = 1.4
    assert fresnel_rp(1.0, n) == pytest.approx(((n - 1) / (n + 1)) ** 2, rel=1e-12)  # normal incidence
    assert fresnel_rp(math.cos(math.atan(n)), n) == pytest.approx(0.0, abs=1e-15)  # Brewster
    assert fresnel_rp(1e-9, n) == pytest.approx(1.0, abs=1e-6)  # grazing


def test_beckmann_is_normalized():
    # int D(h) cos(a) dw = 2 pi int_0^{pi/2} D cos a sin a da = 1
    a = np.linspace(0, np.pi / 2, 200001)
    for m in (0.1, 0.3, 0.6):
        val = np.trapezoid(beckmann(np.cos(a), m) * np.cos(a) * np.sin(a), a) * 2 * np.pi
        assert val == pytest.approx(1.0, rel=1e-4)


def test_malus_helper():
    assert render.malus(0.0, 1e-3) == pytest.approx(1.0)
    assert render.malus(90.0, 1e-3) == pytest.approx(1e-3)
    assert render.malus(45.0, 0.0) == pytest.approx(0.5)


# -- symmetric (DCT) convolution ----------------------------------------------------------------------------
def test_dct_transfer_is_transfer_grid_of_the_doubled_image():
    model = get_model("dipole", n=1.4)
    th = (0.05, 1.5)
    shape = (40, 56)
    full = transfer_grid(model, th, (80, 112), 0.05)
    assert np.allclose(dct_transfer(model, th, shape, 0.05), full[:40, :56], rtol=1e-6, atol=1e-7)
    # large frames interpolate H from a fine radial table: still equal to the direct evaluation
    big = transfer_grid(model, th, (600, 800), 0.02)[:300, :400]
    assert np.max(np.abs(dct_transfer(model, th, (300, 400), 0.02) - big)) < 2e-6


def test_blur_matches_direct_convolution_with_the_model_kernel():
    model = get_model("dipole", n=1.4)
    th = (0.1, 2.0)
    p = 0.05
    k = model.kernel(p, th, energy=0.999)
    half = k.shape[0] // 2
    rng = np.random.default_rng(0)
    n = 4 * half + 64
    img = rng.random((n, n + 8))
    ours = blur(img.astype(np.float32), dct_transfer(model, th, img.shape, p))
    ref = scipy.signal.fftconvolve(np.pad(img, half, mode="symmetric"), k, mode="valid")
    inner = (slice(half, -half), slice(half, -half))
    # the kernel holds 99.9 % of the energy and is pixel-integrated; H is the continuous transfer
    assert np.max(np.abs(ours[inner] - ref[inner])) / img.mean() < 3e-3
    # a uniform field stays uniform (H(0) = 1, symmetric edges): no edge darkening
    flat = blur(np.ones((64, 80), dtype=np.float32), dct_transfer(model, th, (64, 80), p))
    assert np.allclose(flat, 1.0, atol=1e-5)


# -- shadows ----------------------------------------------------------------------------------------------------
def test_shadow_of_a_rectangular_trench():
    p = 0.01
    cuts = np.zeros((20, 400))
    cuts[:, 100:300] = -0.5  # trench 2 mm wide, 0.5 mm deep
    lit = render._shadow_lit(cuts, np.array([math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]), p)
    # lamp towards +x at 45 deg: the trench floor within 0.5 mm of its +x wall is in shadow
    row = lit[10]
    assert row[:100].all() and row[300:].all()
    assert not row[251:300].any() and row[100:249].all()


def test_cut_phantom_has_shadows_and_lit_walls():
    w = small_world()
    sample = w.config.sample("phantom_0.5")
    geo = render._geometry(w, sample)
    assert (geo.cos_i == 0).any()  # cast/attached shadows in the cuts
    assert geo.cos_i.max() > math.cos(math.radians(45)) + 0.1  # walls facing the lamp get more light
    flat = geo.cos_i[5, 5]
    assert flat == pytest.approx(math.cos(math.radians(45)), rel=1e-5)


# -- radiometric calibration ------------------------------------------------------------------------------------
def test_white_reference_reaches_about_60_percent_at_nominal_exposure():
    w = small_world()
    w.set_sample("white")
    w.set_rotator("analyzer", OFFSET)
    cfg = w.config
    e = expected_frame(w, cfg.light.nominal_exposure_s, 1.0)
    g = Scene.sensor(w).channels == 1
    frac = (e[g].mean() - cfg.sensor.black_level) / (cfg.sensor.white_level - cfg.sensor.black_level)
    assert 0.55 < frac < 0.65
    # a white is depolarizing: its image does not depend on the analyzer
    w.set_rotator("analyzer", OFFSET + 90)
    assert np.allclose(expected_frame(w, cfg.light.nominal_exposure_s, 1.0), e)


def _world_model(w, sample, transport, waist_mm=0.0):
    """The model the world renders ``sample`` with: exact transport (the default since issue 15: the "world"
    Monte Carlo tables, the camera's detection) or, after set_transport(w, "dipole"), the dipole."""
    if transport == "dipole":
        render.set_transport(w, "dipole")
        return get_model("dipole", n=sample.n, beam_waist_mm=waist_mm)
    return get_model("mc", g=sample.g, n=sample.n, detection="camera", table="world", beam_waist_mm=waist_mm)


@pytest.mark.parametrize("transport", ["exact", "dipole"])
def test_flat_phantom_diffuse_equals_fresnel_transmitted_total_reflectance(transport):
    # without cuts the phantom is a flat semi-infinite medium: M = Rd * T_p * E cos(45) everywhere
    w = small_world()
    sample = dataclasses.replace(w.config.sample("phantom_0.5"), surface=SurfaceConfig())
    model = _world_model(w, sample, transport)
    m = render._diffuse_exitance(w, sample)
    ci = math.cos(math.radians(45))
    tp = 1 - fresnel_rp(ci, sample.n)
    bands = w.config.light.band_irradiance()
    for c in range(3):
        want = model.total(sample.theta()[c]) * tp * ci * bands[c]
        assert np.allclose(m[c], want, rtol=1e-4)


# -- analyzer: Malus's law with extinction ----------------------------------------------------------------------
def test_pp_ps_follow_malus_with_extinction_and_the_minimum_is_at_offset_plus_90():
    w = small_world()
    w.set_sample("phantom_0.5")
    t = 0.01
    angles = np.arange(0.0, 180.0, 7.5)
    means = []
    for a in angles:
        w.set_rotator("analyzer", a)
        means.append(expected_frame(w, t, 1.0).mean())
    means = np.array(means)
    # I = A + B cos 2(theta_m - offset): linear fit in cos 2 theta, sin 2 theta
    X = np.stack([np.ones_like(angles), np.cos(2 * np.radians(angles)), np.sin(2 * np.radians(angles))], 1)
    a0, b, c = np.linalg.lstsq(X, means, rcond=None)[0]
    phase = 0.5 * math.degrees(math.atan2(c, b))
    assert phase == pytest.approx(OFFSET, abs=0.01)
    assert np.max(np.abs(X @ [a0, b, c] - means)) < 1e-6 * means.mean()
    # the extinction ratio: PS(eps) - PS(eps=0) = eps S, and PP - PS = (1 - eps) S
    w.set_rotator("analyzer", OFFSET)
    pp = expected_frame(w, t, 1.0)
    w.set_rotator("analyzer", OFFSET + 90)
    ps = expected_frame(w, t, 1.0)
    w0 = World(dataclasses.replace(w.config, analyzer=AnalyzerConfig(extinction_ratio=0.0)))
    w0.set_sample("phantom_0.5")
    w0.set_rotator("analyzer", OFFSET + 90)
    ps0 = expected_frame(w0, t, 1.0)
    eps = w.config.analyzer.extinction_ratio
    s = (pp - ps).sum() / (1 - eps)
    assert (ps - ps0).sum() == pytest.approx(eps * s, rel=1e-2)  # float32 rates: ~0.1 % round-off


def test_noisy_sweep_finds_the_crossed_minimum():
    w = small_world()
    w.set_sample("phantom_0.5")
    angles = np.arange(OFFSET + 60, OFFSET + 121, 5.0)
    means = []
    for i, a in enumerate(angles):
        w.set_rotator("analyzer", a)
        m, _ = render_frame(w, 0.01, 1.0, frame_index=1000 + i)
        means.append(m.astype(float).mean())
    X = np.stack([np.ones_like(angles), np.cos(2 * np.radians(angles)), np.sin(2 * np.radians(angles))], 1)
    a0, b, c = np.linalg.lstsq(X, np.array(means), rcond=None)[0]
    minimum = 0.5 * math.degrees(math.atan2(c, b)) + 90.0
    assert minimum == pytest.approx(OFFSET + 90, abs=0.3)


def test_specular_is_skipped_only_when_negligible():
    base = small_world().config
    deep = dataclasses.replace(base, analyzer=AnalyzerConfig(extinction_ratio=1e-9))
    w = World(deep)
    w.set_sample("phantom_0.5")
    w.set_rotator("analyzer", OFFSET + 90)
    _, meta = render_frame(w, 0.01, 1.0)
    assert meta["render"]["specular"] is False
    assert not any(k[0] == "specular_mosaic" for k in w.cache)  # not even computed
    w.set_rotator("analyzer", OFFSET)
    _, meta = render_frame(w, 0.01, 1.0)
    assert meta["render"]["specular"] is True


# -- laser spot ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("sample_id", "transport"), [("phantom_0.5", "exact"), ("skin", "exact"),
                                                      ("phantom_0.5", "dipole"), ("skin", "dipole")])
def test_azimuthal_spot_profile_matches_the_psf_model(sample_id, transport):
    w = small_world(width=320, height=240, read_noise_e=2.0)
    cfg = w.config
    sample = cfg.sample(sample_id)
    line = cfg.laser("red")
    model = _world_model(w, sample, transport, line.waist_mm)
    w.set_sample(sample_id)
    w.set_illumination(False)
    w.set_rotator("analyzer", OFFSET + 90)  # crossed: the glint is suppressed to eps
    spot = (0.6, -0.4)
    power = 0.5 if transport == "dipole" else 0.15  # exact transport's core is sharper: less, not to saturate
    w.set_laser("red", on=True, power_mw=power, spot_mm=spot)
    t = 2e-3
    e = expected_frame(w, t, 1.0)
    assert e.max() < cfg.sensor.white_level  # not saturated
    frame, meta = render_frame(w, t, 1.0, frame_index=7)
    k = cfg.sensor.e_per_count
    p = cfg.optics.pixel_mm
    ch = Scene.sensor(w).channels
    sel_ch = ch == 0  # red pixels
    # measured exitance per incident photon (1/mm^2), undoing sensor, optics and the analyzer's 1/2
    photons = power * line.photons_per_mw_s()
    scale = photons * cfg.optics.exitance_to_pixel_mm2() * line.channel_qe[0] * 0.5 * t
    tin = 1 - fresnel_rp(math.cos(math.radians(line.incidence_deg)), sample.n)
    electrons = (frame.astype(float) - cfg.sensor.black_level) * k - cfg.sensor.dark_current_e_per_s * t
    meas = electrons / scale / tin
    h, wd = cfg.sensor.shape
    x = (np.arange(wd) - (wd - 1) / 2) * p - spot[0]
    y = (np.arange(h) - (h - 1) / 2) * p - spot[1]
    r = np.hypot(x[None, :], y[:, None])
    r_fine = np.linspace(0.0, r.max() + p, 4001)  # spacing ~p/5: linear interpolation is exact to ~1e-4
    truth = np.interp(r, r_fine, model.profile(r_fine, sample.theta()[0]))
    if sample_id == "skin":  # epidermal melanin on the way out, hemoglobin at the entry point
        c_m, c_h = render._pigments(w, sample)
        ci, cj = int(round(spot[1] / p + (h - 1) / 2)), int(round(spot[0] / p + (wd - 1) / 2))
        truth = truth * np.exp(-c_m * sample.skin.b_melanin[0]) * np.exp(-c_h[ci, cj] * sample.skin.b_hemoglobin[0])
    sigma_e = np.sqrt(np.maximum(electrons, 0) + cfg.sensor.read_noise_e**2 + k * k / 12)
    sigma = sigma_e / scale / tin
    edges = np.arange(8, 90, 4) * p  # beyond the core (pixel-averaging is tested through the model below)
    checked = 0
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        ring = sel_ch & (r >= lo) & (r < hi)
        if ring.sum() < 10:
            continue
        m_meas = meas[ring].mean()
        m_true = truth[ring].mean()
        err = np.sqrt((sigma[ring] ** 2).sum()) / ring.sum()
        if m_true < 3 * err:
            break
        assert abs(m_meas - m_true) < 4 * err + 0.01 * m_true, (lo, m_meas, m_true, err)
        checked += 1
    assert checked >= 8
    # the window covers the spot where it is above the floor, not the whole frame
    assert meta["render"]["lasers"]["red"]["window_mm"] > 1.0


def test_spot_window_is_only_where_the_spot_exceeds_the_noise_floor():
    w = small_world()
    w.set_sample("phantom_0.5")
    w.set_illumination(False)
    sizes = []
    for power in (1e-5, 1e-3):
        w.set_laser("red", on=True, power_mw=power)
        _, meta = render_frame(w, 1e-3, 1.0)
        i0, i1, j0, j1 = meta["render"]["lasers"]["red"]["window_px"]
        sizes.append((i1 - i0) * (j1 - j0))
    assert sizes[0] < 0.05 * 256 * 192 < sizes[1]  # a brighter spot stays above the floor farther out
    w.set_laser("red", on=True, power_mw=1e-9)
    _, meta = render_frame(w, 1e-3, 1.0)
    assert "window_px" not in meta["render"]["lasers"]["red"]  # below the floor everywhere: not rendered


def test_parallel_glint_at_the_spot_centre():
    w = small_world()
    w.set_sample("phantom_0.5")
    w.set_illumination(False)
    w.set_laser("green", on=True, power_mw=0.01)
    w.set_rotator("analyzer", OFFSET)
    pp = expected_frame(w, 1e-4, 1.0)
    w.set_rotator("analyzer", OFFSET + 90)
    ps = expected_frame(w, 1e-4, 1.0)
    d = pp - ps
    iy, ix = np.unravel_index(np.argmax(d), d.shape)
    assert abs(iy - 95.5) <= 1.5 and abs(ix - 127.5) <= 1.5  # glint at the spot centre (0, 0)
    assert d[iy, ix] > 10 and abs(d[10, 10]) < 1e-9  # polarized light only at the glint


# -- skin -------------------------------------------------------------------------------------------------------
def test_skin_melanin_is_not_blurred_and_hemoglobin_is():
    w = small_world()
    sample = w.config.sample("skin")
    m = render._diffuse_exitance(w, sample)
    c_m, c_h = render._pigments(w, sample)
    no_pig = dataclasses.replace(sample, skin=dataclasses.replace(
        sample.skin, melanin_base=0.0, melanin_spot_amplitude=0.0, hemoglobin_base=0.0))
    clear = render._diffuse_exitance(World(w.config), no_pig)
    ratio = m / clear
    for c in range(3):
        # melanin acts after the blur: divide it out exactly; what is left is blurred hemoglobin only
        rest = ratio[c] * np.exp(c_m * sample.skin.b_melanin[c])
        hb = np.exp(-c_h * sample.skin.b_hemoglobin[c])
        assert rest.std() < hb.std()  # the hemoglobin texture is smoothed by scattering
        assert np.corrcoef(rest.ravel(), hb.ravel())[0, 1] > 0.5
    # the pigment maps are independent and non-Gaussian (what ICA needs); over several seeds, since one
    # frame holds only a few hundred hemoglobin correlation lengths
    corr = []
    for seed in range(6):
        cm, ch = pigment_maps(sample.skin, (480, 640), 0.05, seed=seed, sample_id="skin")
        corr.append(np.corrcoef(cm.ravel(), ch.ravel())[0, 1])
        for cmap in (cm, ch):
            z = (cmap - cmap.mean()) / cmap.std()
            assert abs((z**3).mean()) > 0.5  # skewed
    assert abs(np.mean(corr)) < 0.05 and np.std(corr) < 0.1


# -- regeneration -----------------------------------------------------------------------------------------------
def test_frames_regenerate_exactly_from_config_and_metadata():
    w = small_world()
    frames = []
    for sid, ang, laser in (("phantom_0.2", OFFSET, False), ("skin", OFFSET + 90, False),
                            ("white", 40.0, True)):
        w.set_sample(sid)
        w.set_rotator("analyzer", ang)
        w.set_laser("blue", on=laser, power_mw=0.2, spot_mm=(1.0, 0.5))
        frames.append(render_frame(w, 0.005, 2.0))
    text = w.config.to_toml()
    for mosaic, meta in frames:
        archived = json.loads(json.dumps(meta))  # metadata as an archive stores it
        again = regenerate(WorldConfig.from_toml(text), archived)
        assert np.array_equal(again, mosaic)
    assert frames[0][1]["frame_index"] != frames[1][1]["frame_index"]
    with pytest.raises(ConfigError, match="config_digest"):
        regenerate(WorldConfig(seed=1), frames[0][1])


def test_lens_cap_gives_a_dark_frame_with_the_configured_level_and_noise():
    w = small_world()
    w.set_sample("white")
    w.set_lens_cap(True)
    cfg = w.config.sensor
    level = cfg.black_level + cfg.dark_current_e_per_s * 4.0 / cfg.e_per_count
    assert np.allclose(expected_frame(w, 4.0, 1.0), level)
    frame, meta = render_frame(w, 4.0, 1.0)
    noise = math.sqrt((cfg.read_noise_e**2 + cfg.dark_current_e_per_s * 4.0) / cfg.e_per_count**2 + 1 / 12)
    assert frame.mean() == pytest.approx(level, abs=0.03)
    assert frame.std() == pytest.approx(noise, rel=0.04)
    assert meta["render"]["lamp"] is False


def test_bad_settings():
    w = small_world()
    with pytest.raises(ConfigError, match="exposure"):
        render_frame(w, 0.0, 1.0)
    with pytest.raises(ConfigError, match="gain"):
        render_frame(w, 0.01, float("nan"))


def test_analysis_split_recovers_the_rendered_diffuse_and_specular():
    # the renderer and labrig.analysis.polarization share one convention (eq. 1-2 there)
    from labrig.analysis.polarization import split_pair

    w = small_world()
    w.set_sample("skin")
    sample = w.config.sample("skin")
    w.set_rotator("analyzer", OFFSET)
    pp, _ = render.photon_rate(w, 0.01, 1.0)
    w.set_rotator("analyzer", OFFSET + 90)
    ps, info = render.photon_rate(w, 0.01, 1.0)
    assert info["specular"]
    d, s = split_pair(pp, ps, extinction=w.config.analyzer.extinction_ratio)
    assert np.allclose(d, Scene.diffuse(w, sample), rtol=1e-4, atol=1e-3 * float(d.mean()) * 1e-3)
    assert np.allclose(s, Scene.specular(w, sample), rtol=1e-3, atol=1e-4 * float(s.mean()))


def test_laser_state_starts_at_the_configured_spot_and_unknown_lines_are_refused_when_rendered():
    cfg = small_world().config
    line = dataclasses.replace(cfg.laser("red"), spot_mm=(2.0, -1.0))
    w = World(dataclasses.replace(cfg, lasers=(line,)))
    assert w.laser("red").spot_mm == (2.0, -1.0)
    w.set_sample("white")
    w.set_illumination(False)
    w.set_laser("red", on=True, power_mw=0.001)
    e = expected_frame(w, 1e-4, 1.0)
    iy, ix = np.unravel_index(np.argmax(e), e.shape)
    p = cfg.optics.pixel_mm
    assert abs((ix - 127.5) * p - 2.0) <= p and abs((iy - 95.5) * p + 1.0) <= p
    w.set_laser("uv", on=True, power_mw=1.0)
    with pytest.raises(ConfigError, match="uv"):
        render_frame(w, 1e-3, 1.0)


_TINY = World(WorldConfig(sensor=SensorConfig(width=64, height=48)))


@settings(max_examples=25, deadline=None)
@given(theta=st.floats(-360.0, 360.0, allow_nan=False), sid=st.sampled_from(["phantom_0.1", "skin", "white"]))
def test_crossed_pairs_sum_to_the_same_light_at_any_angle(theta, sid):
    # I(theta) + I(theta + 90) = D + S (1 + eps) for every theta (eq. 1 of analysis.polarization)
    w = _TINY
    w.set_sample(sid)
    sample = w.config.sample(sid)
    eps = w.config.analyzer.extinction_ratio
    w.set_rotator("analyzer", theta)
    a, _ = render.photon_rate(w, 0.01, 1.0)
    w.set_rotator("analyzer", theta + 90.0)
    b, _ = render.photon_rate(w, 0.01, 1.0)
    total = Scene.diffuse(w, sample).astype(float)
    if sample.specular:
        total = total + Scene.specular(w, sample) * (1 + eps)
    assert np.allclose(a.astype(float) + b, total, rtol=1e-5)


def test_a_small_cache_evicts_but_renders_the_same_frames():
    cfg = small_world().config
    tight = World(dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, cache_mb=1.0)))
    roomy = World(cfg)
    for sid in ("phantom_0.5", "skin", "phantom_0.05", "phantom_0.5"):
        for w in (tight, roomy):
            w.set_sample(sid)
            w.set_rotator("analyzer", OFFSET)
        a, _ = render_frame(tight, 0.01, 1.0, frame_index=3)
        b, _ = render_frame(roomy, 0.01, 1.0, frame_index=3)
        assert np.array_equal(a, b)
    held = sum(render._nbytes(v) for v in tight.cache.values())
    assert held < sum(render._nbytes(v) for v in roomy.cache.values()) / 3


def test_cut_contrast_fades_as_the_phantoms_get_more_translucent():
    # the paper's series: less foundation -> less scattering -> light spreads further under the cuts
    from labrig.sim.samples import PHANTOM_CONCENTRATIONS

    w = small_world(width=320, height=240)
    contrast = []
    for c in PHANTOM_CONCENTRATIONS:  # 0.5 ... 0.05 %
        d = Scene.diffuse(w, w.config.sample(f"phantom_{c:g}"))[1::2, ::2]  # G pixels (odd rows, even columns of RGGB)
        contrast.append(1.0 - np.percentile(d, 0.5) / np.median(d))
    assert all(a > b for a, b in zip(contrast, contrast[1:], strict=False)), contrast


def test_ground_truth_composes_the_frames():
    w = small_world()
    w.set_sample("skin")
    truth = render.ground_truth(w, "skin")
    eps = w.config.analyzer.extinction_ratio
    for theta in (0.0, 30.0, 90.0):
        w.set_rotator("analyzer", OFFSET + theta)
        rate, _ = render.photon_rate(w, 0.01, 1.0)
        want = truth.diffuse_rate / 2 + truth.specular_rate * ((1 - eps) * math.cos(math.radians(theta)) ** 2 + eps)
        assert np.allclose(rate, want, rtol=1e-5)
    assert truth.melanin.shape == truth.hemoglobin.shape == w.config.sensor.shape
    # the world renders exact transport since issue 15 (was: "dipole")
    assert truth.total_reflectance.shape == (3,) and truth.psf_model.name == "mc"
    white = render.ground_truth(w, "white")
    assert white.psf_model is None and not white.specular_rate.any()


def test_radial_table_interpolates_the_profile():
    model = get_model("dipole", n=1.41, beam_waist_mm=0.05)
    th = (0.03, 2.5)
    table = render._RadialTable(0.05, 30.0, lambda r: model.profile(r, th))
    r = np.random.default_rng(1).uniform(0, 30.0, 2000)
    want = model.profile(np.sort(r), th)
    assert np.max(np.abs(table(np.sort(r)) / want - 1)) < 2e-3


@pytest.mark.parametrize("kw", [
    {"sensor": SensorConfig(width=64, height=48, bit_depth=16, bayer="BGGR")},
    {"sensor": SensorConfig(width=64, height=48), "light": LightConfig(azimuth_deg=90.0)},
    {"sensor": SensorConfig(width=64, height=48), "light": LightConfig(incidence_deg=0.0)},
    {"sensor": SensorConfig(width=2, height=2)},
])
def test_unusual_configurations_render_finite_regenerable_frames(kw):
    cfg = WorldConfig(**kw)
    w = World(cfg)
    for sid in ("phantom_0.5", "skin", "white", "dark"):
        w.set_sample(sid)
        w.set_laser("blue", on=True, power_mw=0.01, spot_mm=(0.3, 0.2))
        m, meta = render_frame(w, 0.01, 2.0)
        assert np.isfinite(expected_frame(w, 0.01, 2.0)).all()
        assert np.array_equal(regenerate(cfg, meta), m)


def _with_polarized_fraction(cfg: WorldConfig, sid: str, f: float) -> WorldConfig:
    samples = tuple(dataclasses.replace(s, polarized_fraction=f) if s.id == sid else s for s in cfg.samples)
    return dataclasses.replace(cfg, samples=samples)


@pytest.mark.parametrize("sid", ["phantom_0.2", "skin"])
def test_shallow_polarized_subsurface_light_goes_to_pp_minus_ps(sid):
    # docs/physics.md §1: light scattered just below the surface keeps part of its polarization
    from labrig.analysis.polarization import split_pair

    base = small_world().config
    f = 0.1
    w0, w1 = World(base), World(_with_polarized_fraction(base, sid, f))
    pairs = []
    for w in (w0, w1):
        w.set_sample(sid)
        w.set_rotator("analyzer", OFFSET)
        pp, _ = render.photon_rate(w, 0.01, 1.0)
        w.set_rotator("analyzer", OFFSET + 90)
        ps, _ = render.photon_rate(w, 0.01, 1.0)
        pairs.append(split_pair(pp, ps, extinction=base.analyzer.extinction_ratio))
    (d0, s0), (d1, s1) = pairs
    truth = render.ground_truth(w1, sid)
    assert np.allclose(d1, (1 - f) * d0, rtol=1e-4, atol=1e-6 * d0.max())
    assert np.allclose(s1 - s0, truth.shallow_rate, rtol=1e-3, atol=1e-4 * truth.shallow_rate.max())
    # the shallow light is unblurred: it follows the local shading, so it is sharper than the diffuse light
    assert truth.shallow_rate.max() > 0
    if sid.startswith("phantom"):
        # no light is created or lost: the blur keeps the plane total (H(0) = 1, symmetric edges), so the
        # depolarized plus the shallow light add up to the fully depolarized total
        assert (d1 + truth.shallow_rate).sum() == pytest.approx(d0.sum(), rel=1e-4)


def test_shallow_fraction_scales_the_spot_tail():
    base = small_world().config
    f = 0.2
    tails = []
    for cfg in (base, _with_polarized_fraction(base, "phantom_0.5", f)):
        w = World(cfg)
        w.set_sample("phantom_0.5")
        w.set_illumination(False)
        w.set_rotator("analyzer", OFFSET + 90)
        w.set_laser("red", on=True, power_mw=0.5)
        rate, _ = render.photon_rate(w, 2e-3, 1.0)
        tails.append(rate[95, 140:200])  # 0.6 - 3.6 mm from the centre: no beam light there
    assert np.allclose(tails[1], (1 - f) * tails[0], rtol=1e-5)


def test_cache_budget_counts_objects_arrays():
    """The sensor's maps and a spot's radial table count against ``render.cache_mb`` like plain arrays."""
    world = World(WorldConfig())
    sensor = render.Scene.sensor(world)
    expect = sensor.channels.nbytes + sensor.response.nbytes + (sensor.dark.nbytes if isinstance(sensor.dark, np.ndarray) else 0)
    assert render._nbytes(sensor) == expect > 0
    table = render._RadialTable(0.05, 5.0, lambda r: np.exp(-r))
    assert render._nbytes(table) == table.r.nbytes + table.R.nbytes + table.logR.nbytes + table.slope.nbytes
    assert render._nbytes((sensor, [table])) == expect + render._nbytes(table)


# -- exact transport in the world (issue 15, item 1) -----------------------------------------------------------
def test_world_renders_exact_transport_by_default_and_the_dipole_on_request():
    """The spot and the face's blur share one model: exact transport for phantoms and skin (their g, n), the
    dipole after set_transport; the two worlds' spots differ where diffusion fails (near the source)."""
    w = small_world(width=64, height=48)
    for sid in ("phantom_0.5", "skin"):
        gt = render.ground_truth(w, sid)
        assert gt.psf_model.name == "mc" and gt.psf_model.settings["table"] == "world"
        assert gt.psf_model.settings["g"] == w.config.sample(sid).g
    sample = w.config.sample("phantom_0.5")
    line = w.config.laser("green")
    r = np.array([0.3, 0.6, 1.0, 2.0])
    exact = render._spot_table(w, sample, line, 10.0)(r)
    render.set_transport(w, "dipole")
    assert render.ground_truth(w, "phantom_0.5").psf_model.name == "dipole"
    dip = render._spot_table(w, sample, line, 10.0)(r)
    assert np.max(np.abs(exact / dip - 1)) > 0.1
    with pytest.raises(ConfigError, match="transport"):
        render.set_transport(w, "diffusion")


def test_a_sample_without_a_transport_table_is_refused_with_the_way_out():
    cfg = WorldConfig(sensor=SensorConfig(width=64, height=48))
    odd = dataclasses.replace(cfg.sample("phantom_0.5"), g=0.33)
    w = World(dataclasses.replace(cfg, samples=tuple(odd if s.id == odd.id else s for s in cfg.samples)))
    with pytest.raises(ConfigError, match="set_transport"):
        render.ground_truth(w, "phantom_0.5")
    render.set_transport(w, "dipole")
    assert render.ground_truth(w, "phantom_0.5").psf_model.name == "dipole"


def test_the_transport_is_a_world_config_key():
    """render.transport in the world's TOML chooses the renderer's transport; set_transport overrides it."""
    from labrig.errors import ConfigError
    from labrig.sim.config import RenderConfig, WorldConfig

    wc = WorldConfig(seed=1)
    assert wc.render.transport == "exact"
    back = WorldConfig.from_toml(wc.to_toml().replace('transport = "exact"', 'transport = "dipole"'))
    assert back.render.transport == "dipole"
    with pytest.raises(ConfigError, match="render.transport"):
        RenderConfig(transport="diffusion")
