"""The renderer's shortcuts against plain evaluations: band-limited blur, windowed geometry, float32
specular lobe, the shortened shadow march."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import uniform_filter

from labrig.analysis.psf_models import transfer_grid
from labrig.sim import render
from labrig.sim.config import LightConfig, OpticsConfig, SensorConfig, WorldConfig
from labrig.sim.render import Scene
from labrig.sim.samples import height_map
from labrig.sim.world import World

# 320 x 240 at 0.02 mm: above the size where the transfer is tabulated and band-limited
MEDIUM = WorldConfig(sensor=SensorConfig(width=320, height=240), optics=OpticsConfig(pixel_mm=0.02))


def _local_mean(a: np.ndarray) -> np.ndarray:
    return uniform_filter(np.asarray(a, dtype=np.float64), 15, mode="nearest")


@pytest.mark.parametrize("sid", ["phantom_0.5", "phantom_0.05", "skin", "white"])
def test_fast_scene_matches_the_plain_float64_evaluation(sid):
    w = World(MEDIUM)
    sample = MEDIUM.sample(sid)
    diffuse, specular = Scene.diffuse(w, sample), Scene.specular(w, sample)
    ref_d, ref_s = render.reference_scene(World(MEDIUM), sid)
    # against the local mean of a parallel-analyzer frame (half the diffuse light plus the polarized light):
    # float32 round-off (the lobe's exp(-tan^2 / m^2) amplifies it on steep cut walls) and the band limit
    # stay below 3e-5, where the shot noise of a full pixel is 7e-3
    mean = _local_mean(ref_d / 2 + ref_s)
    assert mean.min() > 0
    assert np.max(np.abs(diffuse - ref_d) / mean) < 3e-5
    assert np.max(np.abs(specular - ref_s) / mean) < 3e-5
    if sid == "skin":  # the float32 lobe where it is not negligible
        big = ref_s > 1e-3 * ref_s.max()
        assert np.max(np.abs(specular[big] / ref_s[big] - 1)) < 2e-5


def test_band_limit_drops_only_frequencies_where_the_transfer_is_below_the_floor():
    w = World(MEDIUM)
    render.set_transport(w, "dipole")  # the dipole's H falls like exp(-2 pi f z_r): a small block is kept
    h, wd = MEDIUM.sensor.shape
    for sid in ("phantom_0.5", "skin"):
        sample = MEDIUM.sample(sid)
        model = render._model(w, sample.psf_model, sample.n, 0.0)
        for c, block in enumerate(render._sample_transfer(w, sample)):
            exact = transfer_grid(model, sample.theta()[c], (2 * h, 2 * wd), MEDIUM.optics.pixel_mm)[:h, :wd]
            k1, k2 = block.shape
            assert k1 < h and k2 < wd  # something is dropped at this pixel size
            dropped = np.ones((h, wd), dtype=bool)
            dropped[:k1, :k2] = False
            assert np.max(np.abs(exact[dropped])) <= render.TRANSFER_FLOOR
            assert np.max(np.abs(block - exact[:k1, :k2])) < 2e-6  # the tabulated transfer


def test_exact_transport_keeps_every_frequency_above_the_floor():
    """Exact transport (the default world) has a sharper core than the dipole: its transfer stays above the
    floor further out; whatever block is kept equals the model's transfer on the grid."""
    w = World(MEDIUM)
    h, wd = MEDIUM.sensor.shape
    for sid in ("phantom_0.5", "skin"):
        sample = MEDIUM.sample(sid)
        model = render._sample_model(w, sample, 0.0)
        assert model.name == "mc"
        for c, block in enumerate(render._sample_transfer(w, sample)):
            exact = transfer_grid(model, sample.theta()[c], (2 * h, 2 * wd), MEDIUM.optics.pixel_mm)[:h, :wd]
            k1, k2 = block.shape
            dropped = np.ones((h, wd), dtype=bool)
            dropped[:k1, :k2] = False
            assert not dropped.any() or np.max(np.abs(exact[dropped])) <= render.TRANSFER_FLOOR
            # the tabulated transfer: two interpolations of a bin-wise Hankel sum that rings at high f (below
            # the table's own MC noise there)
            assert np.max(np.abs(block - exact[:k1, :k2])) < 5e-5


def test_band_limited_transforms_equal_the_full_ones():
    rng = np.random.default_rng(3)
    x = rng.random((48, 64))  # float64: the two orders of the separable transform agree to round-off
    full = render.scipy.fft.dctn(x, type=2, norm="ortho")
    part = render._dct_lowpass(x, (20, 30))
    assert np.allclose(part, full[:20, :30], rtol=0, atol=1e-12)
    padded = np.zeros_like(full)
    padded[:20, :30] = full[:20, :30]
    want = render.scipy.fft.idctn(padded, type=2, norm="ortho")
    assert np.allclose(render._idct_lowpass(full[:20, :30].copy(), x.shape), want, rtol=0, atol=1e-12)


def _plain_geometry(cfg: WorldConfig, surface):
    """Normals and incidence over the whole frame (float32), as the renderer computed them before windows."""
    p = cfg.optics.pixel_mm
    base, cuts = height_map(surface, cfg.sensor.shape, p)
    gy, gx = np.gradient(base + cuts, np.float32(p))
    nz = 1.0 / np.sqrt(gx * gx + gy * gy + np.float32(1.0))
    nx, ny = -gx * nz, -gy * nz
    lv = render._normalize(cfg.light.direction()).astype(np.float32)
    cos_i = np.clip(nx * lv[0] + ny * lv[1] + nz * lv[2], 0.0, None)
    cos_i *= render._shadow_lit(cuts, lv, p)
    return cos_i, nx, ny, nz


@pytest.mark.parametrize("cfg", [
    WorldConfig(sensor=SensorConfig(width=256, height=192)),  # cuts reach the frame's edges
    MEDIUM,
    WorldConfig(sensor=SensorConfig(width=256, height=192), light=LightConfig(azimuth_deg=135.0)),
])
@pytest.mark.parametrize("sid", ["phantom_0.2", "skin"])
def test_windowed_geometry_equals_the_whole_frame_evaluation(cfg, sid):
    sample = cfg.sample(sid)
    geo = render._geometry(World(cfg), sample)
    cos_i, nx, ny, nz = _plain_geometry(cfg, sample.surface)
    assert np.array_equal(geo.cos_i, cos_i)
    win = geo.window
    assert np.array_equal(geo.nx, nx[win]) and np.array_equal(geo.ny, ny[win]) and np.array_equal(geo.nz, nz[win])
    outside = np.ones(cos_i.shape, dtype=bool)
    outside[win] = False
    assert not nx[outside].any() and not ny[outside].any() and np.all(nz[outside] == 1)
    assert geo.nz_min == pytest.approx(float(nz[cos_i > 0].min()), abs=0)
    if sid.startswith("phantom"):
        assert geo.nx.size < cos_i.size  # the flat phantom surface is not evaluated everywhere


def _plain_march(cuts, light_dir, pixel_mm):
    """Every cut point marched over every step (the renderer's march before it stopped early)."""
    lx, ly, lz = (float(v) for v in light_dir)
    horiz = math.hypot(lx, ly)
    lit = np.ones(cuts.shape, dtype=np.float32)
    ii, jj = np.nonzero(cuts < 0)
    if ii.size == 0 or horiz < 1e-9:
        return lit
    rise_per_mm = lz / horiz
    n_steps = int(math.ceil(float(-cuts.min()) / rise_per_mm / pixel_mm)) + 1
    padded = np.pad(cuts, n_steps + 1)
    here = cuts[ii, jj]
    ok = np.ones(ii.size, dtype=bool)
    for k in range(1, n_steps + 1):
        dj, di = int(round(k * lx / horiz)), int(round(k * ly / horiz))
        if dj or di:
            s_mm = math.hypot(dj, di) * pixel_mm
            ok &= padded[ii + n_steps + 1 + di, jj + n_steps + 1 + dj] <= here + np.float32(s_mm * rise_per_mm)
    lit[ii, jj] = ok
    return lit


@pytest.mark.parametrize("azimuth", [0.0, 30.0, 135.0, 270.0])
@pytest.mark.parametrize("incidence", [20.0, 45.0, 70.0])
def test_early_stopping_shadow_march_equals_the_plain_march(azimuth, incidence):
    _, cuts = height_map(MEDIUM.sample("phantom_0.5").surface, (240, 320), 0.05)
    t, a = math.radians(incidence), math.radians(azimuth)
    lv = np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)], dtype=np.float32)
    lit = render._shadow_lit(cuts, lv, 0.05)
    assert np.array_equal(lit, _plain_march(cuts, lv, 0.05))
    assert (lit == 0).any()


@pytest.mark.parametrize("cfg", [MEDIUM, WorldConfig()], ids=["320x240", "640x480"])
def test_frames_do_not_depend_on_what_the_cache_holds(cfg):
    # samples share cached parts (geometry, shading and its transform): a phantom rendered after others, in
    # a fresh world, or with a cache that evicts everything has the same photon rate, bit for bit (at
    # 640 x 480, 0.05 mm, phantom_0.5's blue transfer keeps the whole grid, phantom_0.1's a small block)
    import dataclasses

    tight = dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, cache_mb=0.0))
    rates = {}
    for name, c, before in (("fresh", cfg, ()), ("after", cfg, ("phantom_0.5", "skin")),
                            ("after-rev", cfg, ("phantom_0.05", "phantom_0.2")), ("evicting", tight, ())):
        w = World(c)
        for sid in before + ("phantom_0.1",):
            w.set_sample(sid)
            w.set_rotator("analyzer", 12.3)
            rate, _ = render.photon_rate(w, 0.01, 1.0)
        rates[name] = rate
    for name, rate in rates.items():
        assert np.array_equal(rate, rates["fresh"]), name
