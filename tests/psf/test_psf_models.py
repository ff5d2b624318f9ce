"""PSF models against independent values: published constants, closed forms vs numerical integrals,
analytic transfer functions vs Hankel integrals and 2-D FFTs, and physical limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, special

from labrig.analysis import psf_models as pm
from labrig.errors import InputError

CASES = [
    ("dipole", {"n": 1.4}, (0.05, 1.5)),
    ("dipole", {"n": 1.3}, (0.5, 2.0)),
    ("dipole", {"n": 1.0}, (0.01, 3.0)),
    ("multipole", {"n": 1.4, "thickness_mm": 2.0}, (0.05, 1.5)),
    ("sog", {"channel": "G"}, (0.6, 1.3)),
    ("normalized_diffusion", {}, (0.7, 0.4)),
    ("exponential", {}, (0.5, 0.6)),
]


def _radial_quad(fun, rmax: float, n: int = 400_001) -> float:
    """Simpson on [0, rmax] with r^2 substitution r = u^2 (resolves cores)."""
    u = np.linspace(0.0, math.sqrt(rmax), n)
    r = u * u
    return float(integrate.simpson(fun(r) * 2.0 * u, x=u))


def _extent(model, theta) -> float:
    return 60.0 / max(min(theta[-1], 1.0), 0.05) if model.name != "sog" else 30.0


def test_published_fresnel_constants():
    # docs/physics.md §3: Fdr(1.3) = 0.44476, A = 2.6021; Fdr(1.4) = 0.52949, A = 3.2507
    assert pm.fresnel_fdr(1.3) == pytest.approx(0.44476, abs=5e-6)
    assert pm.dipole_A(1.3) == pytest.approx(2.6021, abs=5e-5)
    assert pm.fresnel_fdr(1.4) == pytest.approx(0.52949, abs=5e-6)
    assert pm.dipole_A(1.4) == pytest.approx(3.2507, abs=5e-5)


@pytest.mark.parametrize(("name", "settings_", "theta"), CASES)
def test_total_equals_plane_integral(name, settings_, theta):
    m = pm.get_model(name, **settings_)
    th = np.array(theta)
    num = _radial_quad(lambda r: 2 * np.pi * r * m.profile(r, th), _extent(m, th))
    assert m.total(th) == pytest.approx(num, rel=2e-4)


@pytest.mark.parametrize("n", [1.0, 1.3, 1.4])
@pytest.mark.parametrize(("mua", "musp"), [(0.01, 1.0), (0.2, 2.0), (1.0, 1.0)])
def test_dipole_total_matches_jensen_closed_form(n, mua, musp):
    m = pm.get_model("dipole", n=n)
    alpha = musp / (mua + musp)
    A = pm.dipole_A(n)
    q = math.sqrt(3 * (1 - alpha))
    rd = alpha / 2 * (1 + math.exp(-4 / 3 * A * q)) * math.exp(-q)  # docs/physics.md §3, Jensen 2001 eq. 7
    assert m.total([mua, musp]) == pytest.approx(rd, rel=1e-12)
    assert float(pm.dipole_total(alpha, n)) == pytest.approx(rd, rel=1e-12)


def test_dipole_limits():
    m = pm.get_model("dipole", n=1.4)
    # no absorption: every photon comes back (alpha' -> 1 gives Rd -> 1)
    assert m.total([1e-9, 1.0]) == pytest.approx(1.0, abs=1e-3)
    # strong absorption: little comes back
    assert m.total([10.0, 0.1]) < 0.01
    # larger mismatch traps more light (lower Rd) at the same optics
    assert pm.get_model("dipole", n=1.0).total([0.1, 1.0]) > m.total([0.1, 1.0])
    # far field: R ~ alpha'/(4 pi) (z_r + z_v) sigma_tr e^{-sigma_tr r}/r^2 for r >> z_v
    mua, musp = 0.1, 1.0
    r = np.array([40.0])
    st_ = math.sqrt(3 * mua * (mua + musp))
    zr = 1 / (mua + musp)
    zv = zr * (1 + 4 * pm.dipole_A(1.4) / 3)
    alpha = musp / (mua + musp)
    far = alpha / (4 * np.pi) * sum(z * st_ * math.exp(-st_ * math.hypot(40, z)) / 40**2 for z in (zr, zv))
    assert m.profile(r, [mua, musp])[0] == pytest.approx(far, rel=0.05)


@pytest.mark.parametrize(("name", "settings_", "theta"), CASES)
def test_transfer_matches_hankel_integral(name, settings_, theta):
    m = pm.get_model(name, **settings_)
    th = np.array(theta)
    tot = m.total(th)
    assert m.transfer(np.array([0.0]), th)[0] == pytest.approx(1.0, abs=1e-12)
    for f in (0.05, 0.3, 1.0):
        h = _radial_quad(lambda r, f=f: 2 * np.pi * r * m.profile(r, th) * special.j0(2 * np.pi * f * r),
                         _extent(m, th)) / tot
        assert m.transfer(np.array([f]), th)[0] == pytest.approx(h, abs=2e-5, rel=1e-3)


def test_point_source_transform_identity():
    # 2-D FT of (1/4pi) z (1+s d) e^{-s d}/d^3 = exp(-z sqrt(s^2 + (2 pi f)^2))/2 (brief), checked here by
    # direct numerical Hankel integral, independent of the model code
    z, s = 0.7, 0.9
    for f in (0.0, 0.2, 0.8):
        def g(r, f=f):
            d = np.sqrt(r * r + z * z)
            term = z * (1 + s * d) * np.exp(-s * d) / d**3 / (4 * np.pi)
            return 2 * np.pi * r * term * special.j0(2 * np.pi * f * r)
        num = _radial_quad(g, 80.0)
        assert num == pytest.approx(math.exp(-z * math.sqrt(s * s + (2 * np.pi * f) ** 2)) / 2, rel=1e-5)


def test_dipole_transfer_matches_fft_of_sampled_profile():
    m = pm.get_model("dipole", n=1.4)
    th = np.array([0.05, 1.5])
    p, n = 0.05, 1024
    x = (np.arange(n) - n // 2) * p
    rr = np.hypot(x[:, None], x[None, :])
    img = m.profile(rr.ravel(), th).reshape(n, n)
    spec = np.fft.rfft2(np.fft.ifftshift(img)).real * p * p / m.total(th)
    h = pm.transfer_grid(m, th, (n, n), p)
    assert h.shape == spec.shape
    assert h[0, 0] == 1.0
    assert np.max(np.abs(spec - h)) < 2e-3


def test_encircled_closed_form_matches_numerical():
    for name, s, th in CASES:
        m = pm.get_model(name, **s)
        rho = np.array([0.1, 1.0, 5.0])
        num = [_radial_quad(lambda r, m=m, th=th: 2 * np.pi * r * m.profile(r, np.array(th)), x, 100_001)
               for x in rho]
        assert np.allclose(m.encircled(rho, th), np.array(num) / m.total(th), atol=2e-5)


def test_beam_convolution_preserves_total_and_multiplies_transfer():
    th = np.array([0.05, 1.5])
    m0 = pm.get_model("dipole", n=1.4)
    m = pm.get_model("dipole", n=1.4, beam_waist_mm=0.4)
    num = _radial_quad(lambda r: 2 * np.pi * r * m.profile(r, th), 80.0, 20_001)
    assert num == pytest.approx(m0.total(th), rel=1e-3)
    for f in (0.1, 0.5, 1.0):
        h = _radial_quad(lambda r, f=f: 2 * np.pi * r * m.profile(r, th) * special.j0(2 * np.pi * f * r),
                         60.0, 20_001) / m0.total(th)
        expect = m0.transfer(np.array([f]), th)[0] * math.exp(-0.5 * (np.pi * 0.4 * f) ** 2)
        assert h == pytest.approx(expect, abs=2e-4)
        assert m.transfer(np.array([f]), th)[0] == pytest.approx(expect, rel=1e-12)
    # far from the axis a narrow beam changes little; at the axis it lowers the peak
    r = np.array([0.0, 10.0])
    assert m.profile(r, th)[0] < m0.profile(r, th)[0]
    assert m.profile(r, th)[1] == pytest.approx(m0.profile(r, th)[1], rel=0.02)
    # the generic convolution agrees with the SoG closed form (Gaussian * Gaussian)
    sog_b = pm.get_model("sog", channel="R", beam_waist_mm=0.3)
    rr = np.geomspace(0.01, 8, 30)
    generic = pm.PSFModel._beam_profile(sog_b, rr, np.array([0.5, 1.0]))
    assert np.allclose(generic, sog_b.profile(rr, [0.5, 1.0]), rtol=2e-3, atol=1e-12)


@pytest.mark.parametrize(("name", "settings_", "theta"), CASES)
def test_kernel_sum_centre_truncation_and_spectrum(name, settings_, theta):
    m = pm.get_model(name, **settings_)
    th = np.array(theta)
    p = 0.1
    k = m.kernel(p, th, energy=0.99)
    s = k.shape[0]
    assert k.shape == (s, s) and s % 2 == 1
    assert k.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.unravel_index(np.argmax(k), k.shape) == (s // 2, s // 2)
    assert np.allclose(k, k.T) and np.allclose(k, k[::-1, :])
    r_e = m.radius_for_energy(th, 0.99)
    assert m.encircled(np.array([r_e]), th)[0] == pytest.approx(0.99, abs=1e-6)
    assert (s // 2) * p <= r_e + p
    assert m.kernel(p, th, energy=0.9).shape[0] <= s
    # the kernel's DFT at frequency f along x equals H(f) times the pixel box sinc(f p), up to truncation
    x = (np.arange(s) - s // 2) * p
    for f in (0.2, 1.0):
        dft = np.sum(k * np.cos(2 * np.pi * f * x)[None, :])
        assert dft == pytest.approx(m.transfer(np.array([f]), th)[0] * np.sinc(f * p), abs=0.012)


def test_kernel_pixel_integration_coarse_pixels():
    # pixels much larger than the dipole's core: the centre pixel must hold the integral, not a sample
    m = pm.get_model("dipole", n=1.4)
    th = np.array([0.5, 20.0])  # z_r = 0.049 mm
    p = 0.5
    k = m.kernel(p, th, energy=0.999)
    centre = m.encircled(np.array([p / 2]), th)[0]  # disk of radius p/2 < square < disk of radius p/sqrt(2)
    outer = m.encircled(np.array([p / math.sqrt(2)]), th)[0]
    raw_centre = k[k.shape[0] // 2, k.shape[0] // 2] * 0.999
    assert centre - 2e-3 < raw_centre < outer + 2e-3


def test_transfer_grid_layouts():
    m = pm.get_model("normalized_diffusion")
    th = [0.5, 0.3]
    h = pm.transfer_grid(m, th, (64, 50), 0.02)
    hf = pm.transfer_grid(m, th, (64, 50), 0.02, rfft=False)
    assert h.shape == (64, 26) and hf.shape == (64, 50) and h.dtype == np.float64
    assert np.allclose(hf[:, :26], h)
    assert h[0, 0] == 1.0 and np.all(h > 0) and np.all(h <= 1.0)
    with pytest.raises(InputError):
        pm.transfer_grid(m, th, (0, 5), 0.02)


@pytest.mark.parametrize(("name", "settings_", "theta"), CASES)
def test_vectorized_ensemble_matches_loop(name, settings_, theta):
    m = pm.get_model(name, **settings_)
    rng = np.random.default_rng(1)
    ens = np.array(theta) * np.exp(rng.normal(0, 0.2, (3, 4, 2)))
    r = np.geomspace(0.01, 5, 7)
    out = m.profile(r, ens)
    assert out.shape == (3, 4, 7)
    assert np.allclose(out[2, 1], m.profile(r, ens[2, 1]))
    assert np.allclose(m.total(ens)[1, 3], m.total(ens[1, 3]))
    f = np.array([0.0, 0.5, 2.0])
    assert m.transfer(f, ens).shape == (3, 4, 3)
    assert np.allclose(m.transfer(f, ens)[0, 2], m.transfer(f, ens[0, 2]))


def test_multipole_limits():
    th = np.array([0.05, 1.5])
    dip = pm.get_model("dipole", n=1.4)
    thick = pm.get_model("multipole", n=1.4, thickness_mm=200.0)
    r = np.geomspace(0.01, 10, 20)
    assert np.allclose(thick.profile(r, th), dip.profile(r, th), rtol=1e-6)
    assert thick.total(th) == pytest.approx(dip.total(th), rel=1e-6)
    totals = [pm.get_model("multipole", n=1.4, thickness_mm=d).total(th) for d in (0.5, 1.0, 3.0, 10.0)]
    assert all(a < b for a, b in zip(totals, totals[1:], strict=False))  # thinner slab: light escapes below
    assert totals[-1] < dip.total(th)


def test_sog_moments_match_deon_table():
    # docs/physics.md §4: <r^2> = 2 sum w_i v_i = 2.7657, 0.1363, 0.0495 mm^2 for R, G, B
    for ch, want in (("R", 2.7657), ("G", 0.1363), ("B", 0.0495)):
        m = pm.get_model("sog", channel=ch)
        mom = _radial_quad(lambda r, m=m: 2 * np.pi * r**3 * m.profile(r, [1.0, 1.0]), 40.0)
        assert mom == pytest.approx(want, rel=2e-3)
        m2 = _radial_quad(lambda r, m=m: 2 * np.pi * r**3 * m.profile(r, [1.0, 2.0]), 80.0)
        assert m2 == pytest.approx(4 * want, rel=2e-3)  # scale multiplies widths


@settings(max_examples=40, deadline=None)
@given(st.floats(1e-3, 2.0), st.floats(0.2, 20.0), st.sampled_from([1.0, 1.33, 1.4, 1.5]))
def test_invert_dipole_round_trip(mua, musp, n):
    m = pm.get_model("dipole", n=n)
    rd = m.total([mua, musp])
    ld = 1.0 / m.sigma_tr([mua, musp])
    a, s = pm.invert_dipole(rd, ld, n)
    assert a == pytest.approx(mua, rel=1e-6)
    assert s == pytest.approx(musp, rel=1e-6)


def test_bad_input_raises_named_errors():
    m = pm.get_model("dipole")
    with pytest.raises(InputError, match="theta"):
        m.profile([1.0], [0.1])
    with pytest.raises(InputError, match="theta"):
        m.profile([1.0], [0.1, np.nan])
    with pytest.raises(InputError, match="r_mm"):
        m.profile([-1.0], [0.1, 1.0])
    with pytest.raises(InputError, match="n"):
        pm.get_model("dipole", n=0.5)
    with pytest.raises(InputError, match="beam_waist_mm"):
        pm.get_model("dipole", beam_waist_mm=-1)
    with pytest.raises(InputError, match="name"):
        pm.get_model("nope")
    with pytest.raises(InputError, match="settings"):
        pm.get_model("dipole", colour="R")
    with pytest.raises(InputError, match="pixel_mm"):
        m.kernel(0.0, [0.1, 1.0])
    with pytest.raises(InputError, match="pixel_mm"):
        m.kernel(1e-4, [0.001, 1.0], max_side=101)
    with pytest.raises(InputError, match="Rd"):
        pm.invert_dipole(1.5, 1.0)
    with pytest.raises(InputError, match="energy"):
        m.kernel(0.1, [0.1, 1.0], energy=1.0)


def test_model_registry_and_bounds():
    assert set(pm.model_names()) >= {"dipole", "sog", "normalized_diffusion", "multipole", "exponential"}
    for name in pm.model_names():
        m = pm.get_model(name)
        assert len(m.bounds) == len(m.param_names)
        assert all(0 < lo < hi for lo, hi in m.bounds)
        assert m.scale_param is None or m.scale_param in m.param_names


def test_encircled_with_beam_matches_numerical_and_kernel_truncates():
    m = pm.get_model("dipole", n=1.4, beam_waist_mm=0.3)
    th = np.array([0.05, 1.5])
    for x in (0.1, 0.5, 2.0, 10.0):
        num = _radial_quad(lambda r: 2 * np.pi * r * m.profile(r, th), x, 20_001) / m.total(th)
        assert m.encircled(np.array([x]), th)[0] == pytest.approx(num, abs=1e-4)
    r_e = m.radius_for_energy(th, 0.99)
    assert m.encircled(np.array([r_e]), th)[0] == pytest.approx(0.99, abs=1e-9)
    # near the axis the beam spreads the light: less energy inside a radius of one waist
    pencil = pm.get_model("dipole", n=1.4)
    assert m.encircled(np.array([0.3]), th)[0] < pencil.encircled(np.array([0.3]), th)[0]
    k = m.kernel(0.1, th, energy=0.99)
    assert k.shape[0] == 2 * math.ceil(r_e / 0.1 - 0.5) + 1 and k.sum() == pytest.approx(1.0)


@settings(max_examples=15, deadline=None)
@given(st.floats(1e-3, 1.0), st.floats(0.3, 30.0), st.floats(0.02, 0.5), st.sampled_from([0.0, 0.1]))
def test_dipole_kernel_and_transfer_invariants(mua, musp, pixel, waist):
    m = pm.get_model("dipole", n=1.4, beam_waist_mm=waist)
    th = np.array([mua, musp])
    f = np.linspace(0, 5, 26)
    h = m.transfer(f, th)
    assert h[0] == pytest.approx(1.0) and np.all(np.diff(h) <= 1e-15) and np.all(h > 0)
    try:
        k = m.kernel(pixel, th, energy=0.95, max_side=801)
    except InputError:
        return  # very low absorption at a fine pixel: refused by max_side, by design
    c = k.shape[0] // 2
    assert k.sum() == pytest.approx(1.0, abs=1e-12) and np.all(k >= 0)
    assert k[c, c] == k.max() and np.allclose(k, k.T) and np.allclose(k, k[:, ::-1])


def test_models_pickle_without_their_caches():
    import pickle

    m = pm.get_model("dipole", n=1.3, beam_waist_mm=0.2)
    r = np.geomspace(0.01, 5, 9)
    before = m.profile(r, [0.1, 1.0])
    back = pickle.loads(pickle.dumps(m))
    assert back.settings == m.settings and np.array_equal(back.profile(r, [0.1, 1.0]), before)
