"""The sensor's noise for linear input (issue 16, item 4): a session's diffuse from its camera calibration, and a
16-bit linear image's a x + b fitted to the image itself (Foi et al. 2008)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from labrig.analysis import translucency as T
from labrig.analysis.photo_noise import fit_poisson_gaussian
from labrig.pipeline import pair_images
from labrig.ui.cli import main

P = 0.05
EPS = 0.004


def _sim_session(path, reflectance, specular, seed, *, calibrated=True):
    """A session as the simulated rig's camera takes it (labrig.sim.sensor: Poisson shot and dark noise, Gaussian
    read noise, rounding, vignetting; the world's sensor, RGGB 12 bit): a dark (2 frames), a white reference
    (PP, PS) and one PP/PS pair of ``reflectance`` (H, W, 3) with ``specular``, and with ``calibrated`` the
    camera's calibration as the sensor holds it."""
    from labrig.analysis.bayer import expand
    from labrig.session import create_session
    from labrig.sim.config import WorldConfig
    from labrig.sim.sensor import Sensor

    h, w = reflectance.shape[:2]
    cfg = dataclasses.replace(WorldConfig().sensor, width=2 * w, height=2 * h)
    sensor = Sensor(cfg, seed=0)
    rng = np.random.default_rng(seed)
    t, gain = 0.01, 1.0
    # photons/s per channel: the white's diffuse half at 2500 counts in each channel's pixels
    photons = 2500.0 * cfg.e_per_count / (np.asarray(cfg.qe) * t) * 2.0

    def frame(d, s, theta):  # I = D/2 + S[(1 - eps) cos^2 + eps] (labrig's convention)
        c2 = np.cos(np.radians(theta)) ** 2
        return sensor.expose(expand((d / 2 + s * ((1 - EPS) * c2 + EPS)) * photons, cfg.bayer), t, gain, rng=rng)

    def pf(n):
        return {"exposure_s": [t] * n, "gain": [gain] * n, "black_level": [float(cfg.black_level)] * n,
                "white_level": [float(cfg.white_level)] * n, "timestamp": [0.0] * n, "polarizer_deg": [0.0] * n}

    s = create_session(path, protocol="test", protocol_text="", operator="t", rig_toml="", steps=["w", "p"])
    s.add_sample("white", "reference")
    s.add_sample("skin", "subject")
    s.begin_step("w")
    dark = s.add_capture("dark", np.stack([sensor.expose(None, t, gain, rng=rng) for _ in range(2)]), pf(2),
                         sample=None, step="w")
    one = np.ones_like(reflectance)
    s.add_capture("white", np.stack([frame(one, 0 * one, 0), frame(one, 0 * one, 90)]), pf(2), sample="white",
                  step="w", attrs={"bayer": cfg.bayer, "pixel_mm": P / 2, "analyzer": ["parallel", "crossed"]})
    s.finish_step("w")
    s.begin_step("p")
    s.add_capture("pair", np.stack([frame(reflectance, specular, 0), frame(reflectance, specular, 90)]), pf(2),
                  sample="skin", step="p", attrs={"bayer": cfg.bayer, "pixel_mm": P / 2, "dark": dark,
                                                  "analyzer": ["parallel", "crossed"]})
    s.finish_step("p")
    s.set_calibration("polarizer", {"extinction": EPS})
    if calibrated:
        s.set_calibration("camera", {"e_per_count": cfg.e_per_count, "read_noise_e": cfg.read_noise_e})
    s.close()
    return path


@pytest.fixture
def skin_scene(scenes):
    src = T.parse_psf_spec(scenes.SKIN1)
    refl = scenes.render(scenes.latent_maps((96, 128), np.random.default_rng(5)), src, P)
    spec = np.zeros_like(refl)
    spec[20:30, 20:50] = 0.15
    return refl, spec, src


def _pair(path):
    from labrig.session import open_session

    with open_session(path, "r") as s:
        return pair_images(s, s.captures(kind="pair")[0], variance=True)


def test_session_density_noise_matches_two_independent_captures(tmp_path, skin_scene):
    """The modelled density noise per pixel against two captures of the same scene with their own dark, white and
    pair (the difference over sqrt 2): within 10 % per channel and per level bin."""
    refl, spec, _ = skin_scene
    a = _pair(_sim_session(tmp_path / "a.h5", refl, spec, 1))
    b = _pair(_sim_session(tmp_path / "b.h5", refl, spec, 2))
    assert a.diffuse_var is not None and "camera calibration" in str(a.noise_source)
    ok = a.valid & b.valid
    emp = (np.log(a.diffuse) - np.log(b.diffuse)) / np.sqrt(2.0)
    # var(-ln y) = var(y) / y^2, at the two captures' mean level (the model's own from each capture)
    model = 0.5 * (a.diffuse_var / a.diffuse**2 + b.diffuse_var / b.diffuse**2)
    for k in range(3):
        lev = refl[..., k][ok]
        edges = np.quantile(lev, [0.0, 0.33, 0.67, 1.0])
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = (lev >= lo) & (lev <= hi)
            ratio = np.std(emp[..., k][ok][sel]) / np.sqrt(np.mean(model[..., k][ok][sel]))
            assert ratio == pytest.approx(1.0, abs=0.10), (k, lo, hi, ratio)


def test_session_without_calibration_has_no_variance(tmp_path, skin_scene):
    refl, spec, _ = skin_scene
    pi = _pair(_sim_session(tmp_path / "u.h5", refl, spec, 3, calibrated=False))
    assert pi.diffuse_var is None and pi.noise_source is None


def test_cli_says_the_sensor_model(tmp_path, skin_scene, capsys):
    refl, spec, src = skin_scene
    path = _sim_session(tmp_path / "c.h5", refl, spec, 4)
    assert main(["translucency", str(path), "-o", str(tmp_path / "o.tif"), "--source-psf", src.to_text(),
                 "--scale", "1.5", "--basis", "default"]) == 0
    out = capsys.readouterr().out
    assert "noise model: the sensor's noise per pixel from the session's camera calibration (5 e-/count" in out


def _pg_image(a, b, seed, shape=(384, 512)):
    """A smooth ramp from 0.005 to 0.9 with a step edge, three channels, with Poisson noise of gain a and Gaussian
    noise of variance b: var = a x + b (Foi et al. 2008, eq. 3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0: shape[0], 0: shape[1]] / np.array(shape, dtype=float)[:, None, None]
    base = (0.005 + 0.9 * xx**1.5) * (1 + 0.1 * np.sin(6 * yy)) * np.where((yy > 0.5) & (xx > 0.3), 0.8, 1.0)
    x = np.stack([base, 0.8 * base, 0.6 * base[::-1]], -1)
    return x, a * rng.poisson(x / a) + rng.normal(0.0, np.sqrt(b), x.shape)


@pytest.mark.parametrize("a, b, b_known", [(1e-4, 4e-6, True), (3e-5, 1e-6, True), (1e-4, 1e-6, True),
                                           (1e-3, 2e-5, False)])
def test_poisson_gaussian_fit_recovers_a_and_b(a, b, b_known):
    """a and b within 15 % (where b is not read from levels of a few Poisson counts: at a = 1e-3 the darkest bin
    holds 15-20 photo-electrons and b scatters by 15-20 % between seeds); the variance at every level within 10 %."""
    _, z = _pg_image(a, b, 7)
    pg = fit_poisson_gaussian(z)
    assert pg.identified, pg.reason
    np.testing.assert_allclose(pg.a, a, rtol=0.15)
    if b_known:
        np.testing.assert_allclose(pg.b, b, rtol=0.15)
    for lev in (0.02, 0.1, 0.5, 0.9):
        np.testing.assert_allclose(pg.variance(np.full(3, lev)), a * lev + b, rtol=0.10)


def test_poisson_gaussian_fit_not_identified_on_one_level():
    rng = np.random.default_rng(2)
    pg = fit_poisson_gaussian(0.3 + rng.normal(0.0, 0.01, (200, 200, 3)))
    assert not pg.identified and "a = " in pg.reason


def _lit_skin(refl):
    """The skin scene tiled 3x3 and lit by a ramp (8 % to 100 %): the levels a fit needs to separate a from b."""
    big = np.tile(refl, (3, 3, 1))
    xx = np.arange(big.shape[1]) / big.shape[1]
    return big * (0.08 + 0.92 * xx)[None, :, None]


def test_linear_image_takes_the_fit_per_pixel(skin_scene):
    """prepare on a 16-bit linear image with Poisson-Gaussian noise: the fit per pixel, said in its notes; the
    density noise per pixel sqrt(a x + b) / x within 15 % (the skin's texture reads as a little signal-dependent
    noise: a 6-25 % high here)."""
    from labrig.retouch import prepare

    refl, _, _ = skin_scene
    a, b = 2e-4, 4e-6
    lit = _lit_skin(refl)
    z = a * np.random.default_rng(9).poisson(lit / a) + np.random.default_rng(10).normal(0.0, np.sqrt(b), lit.shape)
    prep = prepare(z, "linear16", basis="default", pixel_mm=P, white=np.ones(3), faces=())
    assert "Foi et al. 2008" in prep.noise_model
    assert any(line.startswith("noise model: signal-dependent") for line in prep.describe())
    on = (prep.skin.weight > 0) & np.all(z > 0.05, axis=-1)
    want = np.sqrt(a * z + b) / z
    np.testing.assert_allclose(np.median(prep.density_noise[on] / want[on], axis=0), 1.0, atol=0.15)


def test_unidentified_fit_falls_back_to_the_white_level(skin_scene):
    """16-bit rounding alone, or sensor noise below the skin's texture: no a x + b is identified; the white level,
    and the notes say so."""
    from labrig.retouch import prepare

    refl, _, _ = skin_scene
    lit = _lit_skin(refl)
    for z in (np.round(lit * 65535) / 65535, lit + np.random.default_rng(3).normal(0.0, 1e-3, lit.shape)):
        prep = prepare(z, "linear16", basis="default", pixel_mm=P, white=np.ones(3), faces=())
        assert prep.noise_model.startswith("one white level")
        assert any("not identified" in n for n in prep.notes)
        assert any("noise model: one white level" in line for line in prep.describe())


def test_app_state_takes_the_sessions_sensor_noise(tmp_path, skin_scene):
    """The app opens a calibrated session with the same noise as labrig translucency (labrig.retouch.prepare)."""
    from labrig.ui.app.state import AppState

    refl, spec, src = skin_scene
    path = _sim_session(tmp_path / "app.h5", refl, spec, 6)
    st = AppState(str(path), source_psf=src.to_text(), log=lambda *a: None)
    assert st.prep.noise_model.startswith("the sensor's noise per pixel from the session's camera calibration")
    pi = _pair(path)
    ok = pi.valid & np.all(pi.diffuse > 0, axis=-1)
    np.testing.assert_allclose(st.prep.density_noise[ok], np.sqrt(pi.diffuse_var[ok]) / pi.diffuse[ok], rtol=1e-12)
