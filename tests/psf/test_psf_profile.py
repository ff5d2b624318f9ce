"""Spot centre and radial profiles from synthetic Bayer captures of known PSFs."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labrig.analysis import psf_profile as pp
from labrig.analysis.bayer import channel_map
from labrig.analysis.psf_fit import fit_psf
from labrig.analysis.psf_models import get_model
from labrig.errors import InputError

DIPOLE = get_model("dipole", n=1.4)
GAINS = {"R": 1.0, "G": 0.6, "B": 0.3}


def render(fun, centre, shape, pixel_mm, *, pattern="RGGB", gains=None, q=4):
    """Pixel-integrated mosaic of radial function fun(r_mm) -> (counts/s per mm^2) per channel gain."""
    gains = gains or GAINS
    h, w = shape
    off = (np.arange(q) + 0.5) / q - 0.5
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    acc = np.zeros(shape)
    for oy in off:
        for ox in off:
            r = np.hypot(xx + ox - centre[0], yy + oy - centre[1]) * pixel_mm
            acc += fun(r.ravel()).reshape(shape)
    acc *= pixel_mm**2 / q**2
    cmap = channel_map(pattern, shape)
    g = np.array([gains["R"], gains["G"], gains["B"]])[cmap]
    return acc * g


def gauss(sig_mm, total=1e6):
    return lambda r: total * np.exp(-(r**2) / (2 * sig_mm**2)) / (2 * np.pi * sig_mm**2)


@pytest.mark.parametrize("fx", [0.0, 0.25, 0.5, 0.73])
@pytest.mark.parametrize("fy", [0.1, 0.5, 0.9])
def test_spot_centre_subpixel_gaussian(fx, fy):
    centre = (40.0 + fx, 37.0 + fy)
    img = render(gauss(0.03), centre, (80, 80), 0.01)
    x, y = pp.spot_centre(img, pattern="RGGB", channel="G")
    assert math.hypot(x - centre[0], y - centre[1]) < 0.02


def test_spot_centre_dipole_with_saturated_core_glint_and_noise():
    rng = np.random.default_rng(1)
    centre = (60.37, 58.81)
    th = np.array([0.1, 2.0])
    img = render(lambda r: 1e9 * DIPOLE.profile(r, th), centre, (120, 120), 0.02)
    noisy = img + rng.normal(0, 1.0, img.shape) * np.sqrt(img + 1.0)
    sat_level = 0.3 * noisy.max()
    sat = noisy >= sat_level
    noisy = np.minimum(noisy, sat_level)
    valid = ~sat
    valid[70:74, 50:54] = False  # a glint, masked
    noisy[70:74, 50:54] = 5 * sat_level
    x, y = pp.spot_centre(noisy, valid, pattern="RGGB", channel="G", saturated=sat)
    assert math.hypot(x - centre[0], y - centre[1]) < 0.05


def test_radial_profile_noise_free_matches_model_and_core():
    th = np.array([0.05, 1.5])
    p = 0.02
    centre = (100.3, 99.6)
    amp = 1e6
    img = render(lambda r: amp * DIPOLE.profile(r, th), centre, (200, 200), p)
    valid = img < 0.5 * img.max()  # saturated core excluded
    for ch in "RGB":
        prof = pp.radial_profile(img, None, valid, "RGGB", ch, centre, p, n_bins=30)
        want = amp * GAINS[ch] * p * p * DIPOLE.profile(prof.r_mm, th)
        assert np.allclose(prof.value, want, rtol=0.01), ch
        assert prof.r_mm.min() >= prof.excluded_radius_mm
        assert prof.channel == ch and prof.centre_px == centre and prof.pixel_mm == p
        # each channel excludes the core of its own clipped samples (blue, gain 0.3, has none here)
        core_px = prof.excluded_radius_mm / p
        d = np.hypot(*(np.mgrid[0:200, 0:200] - np.array([centre[1], centre[0]])[:, None, None]))
        own = (channel_map("RGGB", img.shape) == "RGB".index(ch)) & ~valid
        if ch == "B":
            assert not own.any() and core_px == 0.0
        else:
            assert core_px == pytest.approx(d[own].max(), abs=1.5)


def test_radial_profile_uses_only_that_channels_samples():
    th = np.array([0.05, 1.5])
    img = render(lambda r: 1e6 * DIPOLE.profile(r, th), (50, 50), (100, 100), 0.02)
    cmap = channel_map("RGGB", img.shape)
    poisoned = img.copy()
    poisoned[cmap != 0] = 1e12
    a = pp.radial_profile(img, None, None, "RGGB", "R", (50, 50), 0.02, r_min_mm=0.05)
    b = pp.radial_profile(poisoned, None, None, "RGGB", "R", (50, 50), 0.02, r_min_mm=0.05)
    assert np.array_equal(a.value, b.value) and np.array_equal(a.n_pixels, b.n_pixels)
    g = pp.radial_profile(img, None, None, "RGGB", "G", (50, 50), 0.02, r_min_mm=0.05)
    assert g.n_pixels.sum() == pytest.approx(2 * a.n_pixels.sum(), rel=0.05)


def test_noise_model_sigma_matches_repeat_scatter():
    th = np.array([0.05, 1.5])
    p = 0.02
    img = render(lambda r: 3e6 * DIPOLE.profile(r, th), (80.2, 79.7), (160, 160), p)
    var = img + 4.0  # shot + read noise, counts^2 (exposure 1 s)
    rng = np.random.default_rng(2)
    vals, sig_no, sig_sc = [], [], []
    for _ in range(40):
        noisy = img + rng.standard_normal(img.shape) * np.sqrt(var)
        prof = pp.radial_profile(noisy, var, None, "RGGB", "G", (80.2, 79.7), p, r_min_mm=0.05, n_bins=20)
        vals.append(prof.value)
        sig_no.append(prof.sigma_noise)
        sig_sc.append(prof.sigma_scatter)
        assert np.all(prof.sigma >= prof.sigma_noise) and np.all(prof.sigma >= prof.sigma_scatter)
    emp = np.std(vals, axis=0, ddof=1)
    ratio = emp / np.mean(sig_no, axis=0)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.15)
    # the line-corrected scatter also estimates the error where the profile is resolved
    ratio_sc = np.mean(sig_sc, axis=0) / emp
    assert np.median(ratio_sc) == pytest.approx(1.0, abs=0.25)


def test_white_normalization_gives_absolute_reflectance():
    p = 0.02
    incident = 2e5  # counts/s that a perfect reflector would give in total, per channel (gain 1)
    rho = 0.95
    white = render(gauss(0.05, total=incident * rho), (60, 60), (120, 120), p, gains={"R": 1, "G": 1, "B": 1})
    inc = pp.incident_from_white(white, None, "RGGB", "G", reflectance=rho)
    assert inc == pytest.approx(incident, rel=1e-3)
    th = np.array([0.05, 1.5])
    img = render(lambda r: incident * DIPOLE.profile(r, th), (100, 100), (200, 200), p,
                 gains={"R": 1, "G": 1, "B": 1})
    prof = pp.to_reflectance(pp.radial_profile(img, None, None, "RGGB", "G", (100, 100), p), inc)
    assert prof.units == "1/mm^2"
    assert np.allclose(prof.value, DIPOLE.profile(prof.r_mm, th), rtol=0.01)
    with pytest.raises(InputError, match="profile"):
        pp.to_reflectance(prof, inc)


def test_end_to_end_capture_to_calibrated_fit():
    rng = np.random.default_rng(3)
    th = np.array([0.05, 1.5])
    p = 0.03
    centre = (130.4, 129.2)
    img = render(lambda r: 2e8 * DIPOLE.profile(r, th), centre, (260, 260), p)
    var = img + 25.0
    noisy = img + rng.standard_normal(img.shape) * np.sqrt(var)
    sat = noisy > 0.2 * noisy.max()
    c = pp.spot_centre(noisy, ~sat, pattern="RGGB", saturated=sat)
    assert math.hypot(c[0] - centre[0], c[1] - centre[1]) < 0.05
    profs = pp.radial_profiles(noisy, var, ~sat, "RGGB", p, saturated=sat, r_min_mm=0.1)
    fit = fit_psf(profs["G"], DIPOLE, seed=1)
    for i, name in enumerate(("mua", "musp")):
        lo, hi = fit.params[name]["ci95"]
        assert lo < th[i] < hi, (name, lo, hi)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(1e-3, 1e3), st.floats(-1e6, 1e6), st.floats(1e-6, 1e6)), min_size=1,
                max_size=20), st.sampled_from(["R", "G", "B", ""]))
def test_csv_round_trip(rows, ch):
    a = np.array(rows, dtype=float)
    prof = pp.RadialProfile(r_mm=a[:, 0], value=a[:, 1], sigma=a[:, 2], n_pixels=np.arange(len(rows)),
                            channel=ch, pixel_mm=0.0123, centre_px=(1.5, 2.25), excluded_radius_mm=0.1)
    back = pp.RadialProfile.from_csv(prof.to_csv())
    assert np.array_equal(back.r_mm, prof.r_mm) and np.array_equal(back.value, prof.value)
    assert np.array_equal(back.sigma, prof.sigma) and np.array_equal(back.n_pixels, prof.n_pixels)
    assert back.channel == ch and back.pixel_mm == 0.0123 and back.centre_px == (1.5, 2.25)
    assert back.r_sd_mm is None
    with_sd = pp.RadialProfile.from_csv(replace(prof, r_sd_mm=0.1 * prof.r_mm).to_csv())
    assert np.array_equal(with_sd.r_sd_mm, 0.1 * prof.r_mm)


def test_csv_minimal_and_errors():
    prof = pp.RadialProfile.from_csv("r_mm,intensity,sigma\n0.1,5,0.5\n0.2,4,0.4\n")
    assert prof.r_mm.tolist() == [0.1, 0.2] and prof.pixel_mm is None and prof.centre_px is None
    with pytest.raises(InputError, match="line 1"):
        pp.RadialProfile.from_csv("r,i,s\n1,2,3\n")
    with pytest.raises(InputError, match="line 3"):
        pp.RadialProfile.from_csv("r_mm,intensity,sigma\n0.1,5,0.5\n0.2,x,0.4\n")
    with pytest.raises(InputError, match="NaN"):
        pp.RadialProfile.from_csv("r_mm,intensity,sigma\n0.1,nan,0.5\n")
    with pytest.raises(InputError, match="no header"):
        pp.RadialProfile.from_csv("")


def test_profile_bad_inputs():
    img = np.ones((20, 20))
    with pytest.raises(InputError, match="channel"):
        pp.radial_profile(img, None, None, "RGGB", "Y", (10, 10), 0.01)
    with pytest.raises(InputError, match="pattern"):
        pp.radial_profile(img, None, None, "RGBX", "R", (10, 10), 0.01)
    with pytest.raises(InputError, match="centre_px"):
        pp.radial_profile(img, None, None, "RGGB", "R", (50, 10), 0.01)
    with pytest.raises(InputError, match="pixel_mm"):
        pp.radial_profile(img, None, None, "RGGB", "R", (10, 10), -1)
    with pytest.raises(InputError, match="valid"):
        pp.radial_profile(img, None, np.ones((3, 3), bool), "RGGB", "R", (10, 10), 0.01)
    with pytest.raises(InputError, match="variance"):
        pp.radial_profile(img, -np.ones((20, 20)), None, "RGGB", "R", (10, 10), 0.01)
    with pytest.raises(InputError, match="image"):
        pp.spot_centre(np.zeros((10, 10)))


def test_bin_average_removes_curvature_bias():
    # a bin mean of a convex profile exceeds the profile at the bin's mean radius (by ~ f'' Var(r)/2); with the
    # bins' radius spread the fit averages the model over each bin and recovers the truth from noise-free data
    from labrig.analysis.psf_fit import fit_psf_lsq

    th = np.array([0.025, 2.25])
    p = 0.05
    centre = (160.3, 159.6)
    img = render(lambda r: 1e6 * DIPOLE.profile(r, th), centre, (320, 320), p, q=3)
    prof = pp.radial_profile(img, None, None, "RGGB", "G", centre, p, n_bins=30)
    assert prof.r_sd_mm is not None and np.all(prof.r_sd_mm > 0) and np.all(prof.r_sd_mm < prof.r_mm)
    sig = 0.01 * prof.value
    naive = fit_psf_lsq((prof.r_mm, prof.value, sig), DIPOLE).params
    averaged = fit_psf_lsq((prof.r_mm, prof.value, sig, prof.r_sd_mm), DIPOLE).params
    assert abs(naive["mua"] / th[0] - 1) > 0.008
    assert abs(averaged["mua"] / th[0] - 1) < 0.004
    assert abs(averaged["musp"] / th[1] - 1) < 0.003


class _DotNumpy:
    """numpy with einsum's dot products done by np.dot (BLAS), as spot_centre and radial_profile did before."""

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def einsum(spec, a, b):
        assert spec == "i,i->"
        return np.dot(a, b)


def _rig_size_spot(seed=3):
    """A noisy dipole spot on a 640 x 480 mosaic (the simulated rig's camera), saturated core and a glint."""
    rng = np.random.default_rng(seed)
    img = render(lambda r: 1e9 * DIPOLE.profile(r, np.array([0.05, 1.5])), (321.3, 238.7), (480, 640), 0.05, q=1)
    noisy = img + rng.normal(0, 1.0, img.shape) * np.sqrt(img + 1.0)
    sat = noisy >= 0.3 * noisy.max()
    valid = ~sat
    valid[250:253, 300:304] = False
    return np.minimum(noisy, 0.3 * noisy.max()), img + 1.0, valid, sat


def test_centre_and_bins_without_blas_dots_equal_them_to_rounding(monkeypatch):
    # the dots of spot_centre's iteration and of the bins' line fits are einsum sums, not np.dot: at 10^4-10^5
    # samples OpenBLAS threads np.dot, and its threads' spin-waits doubled a capture's profile CPU under two
    img, var, valid, sat = _rig_size_spot()
    new_c = pp.spot_centre(img, valid, pattern="RGGB", channel="G", saturated=sat)
    new_p = pp.radial_profile(img, var, valid, "RGGB", "G", new_c, 0.05)
    monkeypatch.setattr(pp, "np", _DotNumpy())
    old_c = pp.spot_centre(img, valid, pattern="RGGB", channel="G", saturated=sat)
    old_p = pp.radial_profile(img, var, valid, "RGGB", "G", new_c, 0.05)
    assert math.hypot(new_c[0] - old_c[0], new_c[1] - old_c[1]) < 1e-9
    assert new_p.r_mm.size == old_p.r_mm.size > 30
    np.testing.assert_array_equal(new_p.value, old_p.value)
    for a, b in ((new_p.sigma, old_p.sigma), (new_p.sigma_scatter, old_p.sigma_scatter),
                 (new_p.r_sd_mm, old_p.r_sd_mm)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)


_THREADS_SCRIPT = """
import sys, numpy as np
sys.path.insert(0, sys.argv[1])
import test_psf_profile as t
from labrig.analysis import psf_profile as pp
img, var, valid, sat = t._rig_size_spot()
c = pp.spot_centre(img, valid, pattern="RGGB", channel="R", saturated=sat)
p = pp.radial_profile(img, var, valid, "RGGB", "R", c, 0.05)
print(repr(c), p.sigma.tobytes().hex(), p.r_sd_mm.tobytes().hex())
"""


def test_profile_is_the_same_under_one_and_two_blas_threads():
    # np.dot split its sum over OpenBLAS's threads, so the centre moved at rounding with their number (a batch
    # worker runs one, the serial command two) and an MCMC chain then diverged from it; einsum's sums do not
    import os
    import subprocess
    import sys
    from pathlib import Path

    out = []
    for n in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": n}
        run = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, str(Path(__file__).parent)], env=env,
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        out.append(run.stdout)
    assert out[0] == out[1]
