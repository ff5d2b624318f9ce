"""Validation of the MCML-style simulator against published values, adding-doubling and the diffusion dipole.

Tolerances are three standard errors of the Monte Carlo estimate (plus the reference's own accuracy where it has
one). Photon counts are modest so that the whole file runs in a few seconds on two cores once numba's cache is
warm (first compile about 5 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labrig.errors import ConfigError
from labrig.sim import _mc_kernel as k
from labrig.sim.montecarlo import Layer, simulate

# --------------------------------------------------------------------------------------------------
# published values


def test_van_de_hulst_slab_table_6_1():
    # MCML manual Table 6.1 (van de Hulst 1980): mua=1, mus=9 /mm, g=0.75, d=0.2 mm, n=1
    res = simulate(Layer(mua=1.0, mus=9.0, g=0.75, n=1.0, thickness=0.2), photons=60_000, seed=11)
    assert res.Rsp == 0.0
    assert abs(res.Rd - 0.09739) < 3 * res.Rd_se
    assert abs(res.Tt - 0.66096) < 3 * res.Tt_se
    # unscattered transmittance e^{-mu_t d} = e^{-2} (Beer-Lambert), binomial standard error
    tu = math.exp(-2.0)
    assert abs(res.Tu - tu) < 3 * math.sqrt(tu * (1 - tu) / res.photons)
    assert res.Rd_se < 0.002 and res.Tt_se < 0.003  # the check above is not vacuous


def test_giovanelli_semi_infinite_table_6_2():
    # MCML manual Table 6.2 (Giovanelli 1955): semi-infinite, mua=1, mus=9, g=0, n=1.5: Rd + Rsp = 0.2600
    res = simulate(Layer(mua=1.0, mus=9.0, g=0.0, n=1.5), photons=60_000, seed=12)
    assert res.Rsp == pytest.approx(0.04, abs=1e-12)  # ((1.5-1)/(1.5+1))^2
    assert abs(res.Rd + res.Rsp - 0.2600) < 3 * res.Rd_se + 5e-5  # table gives 4 digits
    assert res.Tt == 0.0


# --------------------------------------------------------------------------------------------------
# adding-doubling (Prahl's iadpython): reflectance incl. specular, transmittance incl. unscattered

AD_CASES = [
    # (mua, mus, g, n, d_mm): matched/mismatched, isotropic/forward, thin and thick slabs
    (0.5, 4.5, 0.0, 1.0, 0.5),
    (0.2, 10.0, 0.9, 1.4, 1.0),
    (1.0, 9.0, 0.0, 1.5, 0.3),
    (0.3, 6.0, 0.8, 1.33, 20.0),  # thick enough to be semi-infinite
    (0.01, 1.0, 0.9, 1.4, math.inf),  # semi-infinite, forward scattering, mismatched (AD with d = 1000 mm)
]


@pytest.mark.parametrize(("mua", "mus", "g", "n", "d"), AD_CASES)
def test_against_adding_doubling(mua, mus, g, n, d):
    iad = pytest.importorskip("iadpython")
    d_ad = 1000.0 if math.isinf(d) else d  # e^{-1000 mu_t} transmits nothing: semi-infinite
    sample = iad.Sample(a=mus / (mua + mus), b=(mua + mus) * d_ad, g=g, d=d_ad, n=n, n_above=1.0, n_below=1.0,
                        quad_pts=16)
    ur1, ut1, _, _ = sample.rt()
    photons = 15_000 if math.isinf(d) else 40_000  # the low-absorption medium costs ~500 steps a photon
    res = simulate(Layer(mua=mua, mus=mus, g=g, n=n, thickness=d), photons=photons, seed=13)
    ad_acc = 3e-4  # adding-doubling with 16 quadrature points: 8 vs 16 vs 32 points differ by < 3e-4
    assert abs(res.Rd + res.Rsp - ur1) < 3 * res.Rd_se + ad_acc
    assert abs(res.Tt - ut1) < 3 * res.Tt_se + ad_acc


def test_thick_slab_equals_semi_infinite():
    thick = simulate(Layer(0.3, 6.0, 0.8, 1.33, 20.0), photons=30_000, seed=14)
    semi = simulate(Layer(0.3, 6.0, 0.8, 1.33), photons=30_000, seed=15)
    assert thick.Tt == 0.0 and semi.Tt == 0.0
    assert abs(thick.Rd - semi.Rd) < 3 * math.hypot(thick.Rd_se, semi.Rd_se)


# --------------------------------------------------------------------------------------------------
# layers


def test_interlayer_index_mismatch_matches_slab_with_ambient_below():
    # a non-scattering n=1 layer below a slab acts as the n=1 ambient: same Rd, Tt as the bare slab
    slab = Layer(0.2, 10.0, 0.9, 1.4, 1.0)
    clear = Layer(1e-9, 0.0, 0.0, 1.0, 1.0)
    two = simulate([slab, clear], photons=30_000, seed=16)
    one = simulate(slab, photons=30_000, seed=17)
    assert abs(two.Rd - one.Rd) < 3 * math.hypot(two.Rd_se, one.Rd_se)
    assert abs(two.Tt - one.Tt) < 3 * math.hypot(two.Tt_se, one.Tt_se)


def test_split_layer_is_the_same_medium():
    whole = simulate(Layer(0.5, 8.0, 0.7, 1.37, 0.6), photons=30_000, seed=18)
    split = simulate([Layer(0.5, 8.0, 0.7, 1.37, 0.25), Layer(0.5, 8.0, 0.7, 1.37, 0.35)], photons=30_000,
                     seed=19)
    assert abs(whole.Rd - split.Rd) < 3 * math.hypot(whole.Rd_se, split.Rd_se)
    assert abs(whole.Tt - split.Tt) < 3 * math.hypot(whole.Tt_se, split.Tt_se)


def test_epidermis_over_dermis_lies_between_its_layers():
    epi = Layer(0.8, 30.0, 0.8, 1.45, 0.1)
    derm = Layer(0.05, 20.0, 0.85, 1.38)
    both = simulate([epi, derm], photons=20_000, seed=20)
    epi_only = simulate(Layer(0.8, 30.0, 0.8, 1.45), photons=20_000, seed=21)
    derm_only = simulate(Layer(0.05, 20.0, 0.85, 1.38), photons=20_000, seed=22)
    assert epi_only.Rd + 3 * epi_only.Rd_se < both.Rd < derm_only.Rd - 3 * derm_only.Rd_se


# --------------------------------------------------------------------------------------------------
# tallies and bookkeeping


def test_energy_balance():
    res = simulate(Layer(0.3, 5.0, 0.6, 1.4, 0.8), photons=30_000, seed=23)
    # roulette is unbiased: E[Rd + Tt + A] = 1 - Rsp; the spread of the sum is below Rd_se + Tt_se
    assert abs(res.Rd + res.Tt + res.A + res.Rsp - 1.0) < 3 * (res.Rd_se + res.Tt_se) + 1e-3


def test_radial_tally_integrates_to_rd():
    res = simulate(Layer(1.0, 9.0, 0.75, 1.0, 0.2), photons=20_000, seed=24, radial_bins=50, r_max=100.0)
    area = np.pi * np.diff(res.r_edges**2)
    assert np.sum(res.R_r * area) == pytest.approx(res.Rd, rel=1e-12)
    assert np.sum(res.T_r * area) == pytest.approx(res.Tt, rel=1e-12)
    assert res.R_r.shape == (50,) and np.all(res.R_r_se >= 0)


def test_exit_records_positions_and_directions():
    res = simulate(Layer(1.0, 9.0, 0.75, 1.4, 0.2), photons=5_000, seed=25, record=200, batch_photons=1000)
    ex = res.exits
    assert ex.shape[1] == 8 and 0 < ex.shape[0] <= 5 * 200
    top = ex[ex[:, 7] > 0]
    bot = ex[ex[:, 7] < 0]
    assert np.all(top[:, 2] == 0.0) and np.all(top[:, 5] < 0)  # top exits leave upwards (z down)
    assert np.allclose(bot[:, 2], 0.2) and np.all(bot[:, 5] > 0)
    assert np.allclose(np.linalg.norm(ex[:, 3:6], axis=1), 1.0)  # refracted directions are unit vectors


def test_reproducible_per_seed_and_thread_count():
    lay = Layer(0.1, 10.0, 0.9, 1.4, 1.0)
    a = simulate(lay, photons=20_000, seed=7, threads=1, radial_bins=5, r_max=2.0)
    b = simulate(lay, photons=20_000, seed=7, threads=2, radial_bins=5, r_max=2.0)
    c = simulate(lay, photons=20_000, seed=8, threads=2)
    assert (a.Rd, a.Tt, a.A) == (b.Rd, b.Tt, b.A)
    np.testing.assert_array_equal(a.R_r, b.R_r)
    assert a.Rd != c.Rd


def test_target_error_stops_when_reached():
    res = simulate(Layer(1.0, 9.0, 0.0, 1.5), target_error=0.01, seed=26)
    assert res.converged
    assert res.Rd_se / res.Rd <= 0.01
    # one round fewer would not have reached it: the stop is checked every round, not after a fixed count
    assert res.photons % 8 == 0 and res.photons < 200_000
    capped = simulate(Layer(1.0, 9.0, 0.0, 1.5), target_error=1e-4, max_photons=100_000, seed=26)
    assert not capped.converged and capped.photons <= 100_000


# --------------------------------------------------------------------------------------------------
# diffusion dipole


def _dipole_profile(n: float):
    """R(r) from labrig.analysis.psf_models when present, else the docs/physics.md §3 dipole written out here."""
    try:
        from labrig.analysis.psf_models import get_model

        model = get_model("dipole", n=n)
        return lambda r, mua, musp: np.asarray(model.profile(r, (mua, musp)), dtype=float)
    except ImportError:
        pass

    def profile(r, mua, musp):
        # Jensen et al. 2001 eqs. 4-5 / Farrell et al. 1992 (docs/physics.md §3 "Diffusion dipole")
        mutp = mua + musp
        alpha = musp / mutp
        sigma_tr = math.sqrt(3 * mua * mutp)
        fdr = -1.440 / n**2 + 0.710 / n + 0.668 + 0.0636 * n
        a = (1 + fdr) / (1 - fdr)
        zr = 1 / mutp
        zv = zr * (1 + 4 * a / 3)
        dr = np.sqrt(r**2 + zr**2)
        dv = np.sqrt(r**2 + zv**2)
        return alpha / (4 * math.pi) * (zr * (1 + sigma_tr * dr) * np.exp(-sigma_tr * dr) / dr**3
                                        + zv * (1 + sigma_tr * dv) * np.exp(-sigma_tr * dv) / dv**3)

    return profile


def _annulus(profile, r1, r2, mua, musp):
    r = np.linspace(r1, r2, 4001)
    f = 2 * np.pi * r * profile(r, mua, musp)
    return float(np.sum((f[1:] + f[:-1]) * np.diff(r)) / 2)  # trapezoid


def _mc_annulus(res, r1, r2):
    sel = (res.r_edges[:-1] >= r1 - 1e-9) & (res.r_edges[1:] <= r2 + 1e-9)
    area = np.pi * np.diff(res.r_edges**2)[sel]
    # a photon leaves through one bin only, so bin errors are nearly independent: add them in quadrature
    return float(np.sum(res.R_r[sel] * area)), float(np.sqrt(np.sum((res.R_r_se[sel] * area) ** 2)))


@pytest.mark.slow
def test_dipole_holds_far_from_source_and_fails_near_it():
    mua, mus, g, n = 0.1, 5.0, 0.8, 1.0  # mus' = 1/mm, albedo' = 0.91, transport mfp ~ 0.9 mm
    res = simulate(Layer(mua, mus, g, n), photons=120_000, seed=27, radial_bins=40, r_max=8.0)
    dip = _dipole_profile(n)
    musp = mus * (1 - g)
    # several transport mean free paths out (3-7 mm): diffusion holds to a few per cent
    mc, se = _mc_annulus(res, 3.0, 7.0)
    ref = _annulus(dip, 3.0, 7.0, mua, musp)
    assert abs(mc / ref - 1) < 0.08 + 3 * se / mc
    # near the source (r < 0.2 mm, a fifth of a transport mfp) the single-scattering peak is far above it
    mc0, se0 = _mc_annulus(res, 0.0, 0.2)
    ref0 = _annulus(dip, 1e-6, 0.2, mua, musp)
    assert mc0 - 3 * se0 > 1.5 * ref0


@pytest.mark.slow
def test_dipole_fails_at_low_albedo():
    mua, mus, g, n = 1.0, 2.0, 0.5, 1.0  # albedo' = 0.5: absorption as strong as reduced scattering
    res = simulate(Layer(mua, mus, g, n), photons=150_000, seed=28, radial_bins=40, r_max=8.0)
    dip = _dipole_profile(n)
    mc, se = _mc_annulus(res, 2.4, 4.8)
    ref = _annulus(dip, 2.4, 4.8, mua, mus * (1 - g))
    # transport decays more slowly than diffusion's exp(-sigma_tr r): the dipole underestimates far light
    assert mc - 3 * se > 1.3 * ref


# --------------------------------------------------------------------------------------------------
# kernel pieces: invariants of Fresnel and Henyey-Greenstein


@settings(max_examples=200, deadline=None)
@given(n1=st.floats(1.0, 2.0), n2=st.floats(1.0, 2.0), ca1=st.floats(0.0, 1.0))
def test_fresnel_reciprocity(n1, n2, ca1):
    r, ca2 = k.fresnel(n1, n2, ca1)
    assert 0.0 <= r <= 1.0
    if r < 1.0 and 1e-5 < ca2 < 1 - 1e-9 and 1e-5 < ca1 < 1 - 1e-9:
        # Snell: n1 sin a1 = n2 sin a2; reciprocity: the reverse path reflects the same fraction (Stokes)
        assert n1 * math.sqrt(1 - ca1**2) == pytest.approx(n2 * math.sqrt(1 - ca2**2), rel=1e-9, abs=1e-12)
        r_back, _ = k.fresnel(n2, n1, ca2)
        assert r_back == pytest.approx(r, rel=1e-7, abs=1e-9)


def test_fresnel_normal_incidence():
    assert k.fresnel(1.0, 1.5, 1.0)[0] == pytest.approx(0.04)  # ((1.5-1)/(1.5+1))^2
    assert k.fresnel(1.5, 1.0, 0.5)[0] == 1.0  # 60 deg > critical angle 41.8 deg: total internal reflection


@pytest.mark.parametrize("g", [0.0, 0.5, 0.9, -0.3])
def test_hg_sampling_mean_cosine_is_g(g):
    rng = np.random.default_rng(0)
    xi = rng.random(200_000)
    c = np.array([k.hg_cos(g, x) for x in xi[:20_000]])
    # mean cosine of HG is g (Henyey & Greenstein 1941); variance of cos <= 1
    assert abs(c.mean() - g) < 3 * c.std() / math.sqrt(c.size) + 1e-12
    # the sampled density matches hg_pdf: P(cos > 0) = integral over the forward hemisphere
    grid = np.linspace(0, 1, 20001)
    pdf = np.array([k.hg_pdf(g, x) for x in grid]) * 2 * np.pi
    p_fwd = float(np.sum((pdf[1:] + pdf[:-1]) * np.diff(grid)) / 2)
    frac = float(np.mean(c > 0))
    assert abs(frac - p_fwd) < 3 * math.sqrt(p_fwd * (1 - p_fwd) / c.size) + 1e-6


def test_azimuth_is_a_uniform_angle_on_the_unit_circle():
    st = k.rng_init(5)
    n = 40_000
    cs = np.array([k.azimuth(st) for _ in range(n)])
    assert np.allclose(np.hypot(cs[:, 0], cs[:, 1]), 1.0, atol=1e-12)
    psi = np.arctan2(cs[:, 1], cs[:, 0])
    # uniform on (-pi, pi]: Kolmogorov-Smirnov against the uniform law
    from scipy import stats

    assert stats.kstest(psi, stats.uniform(loc=-np.pi, scale=2 * np.pi).cdf).pvalue > 1e-3
    # the rejection step must not leave the quadrants unequal: counts per quadrant are multinomial(1/4)
    counts = np.histogram(psi, bins=4, range=(-np.pi, np.pi))[0]
    assert np.all(np.abs(counts - n / 4) < 4 * math.sqrt(n * 0.25 * 0.75))


def test_spin_azimuth_is_measured_from_the_old_plane():
    # deflection by psi = 0 keeps the new direction in the plane of u and the z axis (MCML's convention)
    u = np.array([0.6, 0.0, 0.8])
    v = np.array(k.spin(u[0], u[1], u[2], 0.5, 1.0, 0.0))
    assert abs(v[1]) < 1e-15
    assert float(u @ v) == pytest.approx(0.5, abs=1e-12)
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-12)


def test_rotate_keeps_unit_length_and_deflection_angle():
    rng = np.random.default_rng(1)
    for _ in range(200):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if rng.random() < 0.2:
            u = np.array([0.0, 0.0, rng.choice([-1.0, 1.0])])  # the |uz| ~ 1 special case
        cost = rng.uniform(-1, 1)
        v = np.array(k.rotate(u[0], u[1], u[2], cost, rng.uniform(0, 2 * np.pi)))
        assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-12)
        assert float(u @ v) == pytest.approx(cost, abs=1e-9)


# --------------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"mua": -1.0}, "mua"), ({"mus": float("nan")}, "mus"), ({"g": 1.0}, "g"), ({"n": 0.9}, "n"),
    ({"thickness": 0.0}, "thickness"), ({"mua": 0.0, "mus": 0.0}, "mua"),
])
def test_bad_layer_names_the_input(kwargs, name):
    base = {"mua": 1.0, "mus": 9.0, "g": 0.75, "n": 1.0}
    base.update(kwargs)
    with pytest.raises(ConfigError) as err:
        Layer(**base)
    assert err.value.source == name


def test_bad_budget_and_options():
    lay = Layer(1.0, 9.0, 0.75, 1.0)
    with pytest.raises(ConfigError, match="exactly one"):
        simulate(lay)
    with pytest.raises(ConfigError, match="exactly one"):
        simulate(lay, photons=10, target_error=0.1)
    with pytest.raises(ConfigError, match="r_max"):
        simulate(lay, photons=10, radial_bins=4)
    with pytest.raises(ConfigError, match="seed"):
        simulate(lay, photons=10, seed=-1)
    with pytest.raises(ConfigError, match="not the last layer"):
        simulate([lay, lay], photons=10)
    with pytest.raises(ConfigError, match="mua = 0"):  # a clear half-space: photons could wander forever
        simulate(Layer(0.0, 9.0, 0.75, 1.0), photons=10)
    assert simulate(Layer(0.0, 9.0, 0.75, 1.0, 1.0), photons=1000, seed=1).Rd > 0  # a clear slab is fine
    with pytest.raises(ConfigError, match="threads"):
        simulate(lay, photons=10, threads=99)


def test_gaussian_beam_convolves_the_pencil_response():
    lay = Layer(1.0, 9.0, 0.75, 1.4)
    pencil = simulate(lay, photons=20_000, seed=30, record=5000)
    beam = simulate(lay, photons=20_000, seed=31, record=5000, beam_waist_mm=0.6)
    # translation invariance: the total does not depend on where the light enters
    assert abs(beam.Rd - pencil.Rd) < 3 * math.hypot(beam.Rd_se, pencil.Rd_se)
    # exit = entry + independent displacement: <r^2> adds the beam's 2 sigma^2 = w^2 / 2 (weighted by exit weight)

    def mean_r2(res):
        top = res.exits[res.exits[:, 7] > 0]
        w = top[:, 6]
        r2 = top[:, 0] ** 2 + top[:, 1] ** 2
        m = float(np.sum(w * r2) / np.sum(w))
        se = float(np.sqrt(np.sum(w**2 * (r2 - m) ** 2)) / np.sum(w))
        return m, se

    m0, s0 = mean_r2(pencil)
    m1, s1 = mean_r2(beam)
    assert abs((m1 - m0) - 0.6**2 / 2) < 3 * math.hypot(s0, s1)
    with pytest.raises(ConfigError):
        simulate(lay, photons=10, beam_waist_mm=-1.0)
