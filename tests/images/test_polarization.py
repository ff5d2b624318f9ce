"""Polarization split, per-pixel angle fit and Malus calibration fit, against the forward model."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis import polarization as pol
from labrig.errors import InputError


def analyzer(D, S, theta_deg, eps, theta0_deg=0.0):
    """Forward model: I = D/2 + S [(1 - eps) cos^2(theta - theta0) + eps] (docs/physics.md §1, polarization split)."""
    c2 = np.cos(np.deg2rad(theta_deg - theta0_deg)) ** 2
    return D / 2 + S * ((1 - eps) * c2 + eps)


@pytest.mark.parametrize("eps", [0.0, 0.003, 0.05])
def test_split_pair_inverts_forward_model(eps):
    rng = np.random.default_rng(0)
    D = rng.uniform(0.1, 1.0, (8, 9, 3))
    S = rng.uniform(0.0, 0.5, (8, 9, 3))
    pp, ps = analyzer(D, S, 0.0, eps), analyzer(D, S, 90.0, eps)
    d, s = pol.split_pair(pp, ps, extinction=eps)
    assert np.allclose(d, D) and np.allclose(s, S)
    d2, s2 = pol.split_pair(pp, ps, extinction=eps, paper_convention=True)
    assert np.allclose(d2, D) and np.allclose(s2, 2 * S)


def test_split_pair_ideal_limit_and_errors():
    d, s = pol.split_pair(np.array([3.0]), np.array([1.0]))
    assert d.tolist() == [2.0] and s.tolist() == [2.0]  # D = 2 PS, S = PP - PS
    with pytest.raises(InputError, match="extinction"):
        pol.split_pair(np.ones(2), np.ones(2), extinction=1.0)
    with pytest.raises(InputError, match="pp"):
        pol.split_pair(np.array([np.nan]), np.ones(1))


def test_fit_angles_recovers_maps_and_orientation():
    rng = np.random.default_rng(1)
    eps = 0.01
    D = rng.uniform(0.1, 1.0, (16, 16))
    S = rng.uniform(0.05, 0.5, (16, 16))
    th0 = rng.uniform(-80, 80, (16, 16))
    ang = np.array([0.0, 30.0, 60.0, 90.0, 120.0, 150.0])
    ims = np.stack([analyzer(D, S, a, eps, th0) for a in ang])
    fit = pol.fit_angles(ims, ang, extinction=eps)
    assert np.allclose(fit.diffuse, D) and np.allclose(fit.specular, S)
    assert np.allclose(fit.theta0_deg, th0) and np.allclose(fit.rms, 0, atol=1e-12)
    # Three angles suffice; with theta0 = 0 the fit agrees with the PP/PS split (a second method).
    ims3 = np.stack([analyzer(D, S, a, eps) for a in (0.0, 45.0, 90.0)])
    f3 = pol.fit_angles(ims3, [0.0, 45.0, 90.0], extinction=eps)
    d2, s2 = pol.split_pair(ims3[0], ims3[2], extinction=eps)
    assert np.allclose(f3.diffuse, d2) and np.allclose(f3.specular, s2)
    with pytest.raises(InputError, match="angles_deg"):
        pol.fit_angles(ims3, [0.0, 180.0, 90.0])


def test_fit_malus_exact_and_errors():
    ang = np.arange(0, 180, 15.0)
    y = analyzer(0.0, 1000.0, ang, 0.002, 37.0)
    f = pol.fit_malus(ang, y)
    assert f.parallel_deg == pytest.approx(37.0) and f.crossed_deg == pytest.approx(127.0)
    assert f.extinction == pytest.approx(0.002) and f.amplitude == pytest.approx(1000 * 0.998 / 2)
    with pytest.raises(InputError, match="angles_deg"):
        pol.fit_malus([0, 90, 180, 270], [1, 0, 1, 0])
    with pytest.raises(InputError, match="intensities"):
        pol.fit_malus(ang, -y)


@pytest.mark.parametrize("given_sigma", [True, False])
def test_fit_malus_uncertainty_is_calibrated(given_sigma):
    rng = np.random.default_rng(7)
    ang = np.arange(0.0, 180.0, 10.0)
    true_par, eps, amp, noise = 172.3, 0.01, 500.0, 8.0
    trials = 600
    z_ang, z_eps = [], []
    for _ in range(trials):
        y = analyzer(0.0, amp, ang, eps, true_par) + rng.normal(0, noise, ang.size)
        f = pol.fit_malus(ang, y, sigma=noise if given_sigma else None)
        d = (f.parallel_deg - true_par + 90.0) % 180.0 - 90.0  # wrapped difference
        z_ang.append(d / f.parallel_sigma_deg)
        z_eps.append((f.extinction - eps) / f.extinction_sigma)
    for z in (np.abs(z_ang), np.abs(z_eps)):
        # binomial 1-sigma of a 95 % coverage over 600 trials is 0.9 %; allow about 3 sigma
        assert 0.92 < np.mean(z < 1.96) < 0.975
        assert 0.63 < np.mean(z < 1.0) < 0.73


def test_split_agrees_with_the_simulated_renderer_convention():
    # Contract with labrig.sim.render: the renderer's analyzer law and this split are inverses.
    from labrig.sim.render import malus

    D, S, eps = np.array([0.8, 0.3]), np.array([0.2, 0.05]), 0.004
    pp = D / 2 + S * malus(0.0, eps)
    ps = D / 2 + S * malus(90.0, eps)
    d, s = pol.split_pair(pp, ps, extinction=eps)
    assert np.allclose(d, D) and np.allclose(s, S)
    ang = np.array([0.0, 45.0, 90.0, 135.0])
    fit = pol.fit_angles(np.stack([D / 2 + S * malus(a, eps) for a in ang]), ang, extinction=eps)
    assert np.allclose(fit.diffuse, D) and np.allclose(fit.specular, S)

