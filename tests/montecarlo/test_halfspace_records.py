"""The scaling run (sim/montecarlo.py halfspace_records): reproducible, refuses what cannot end, and its
photons are the same transport as simulate()'s (radial reflectance of a direct run, after scaling)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrig.errors import ConfigError
from labrig.sim.montecarlo import Layer, halfspace_records, simulate

pytest.importorskip("numba")


def test_records_are_reproducible_and_independent_of_threads():
    a = halfspace_records(0.7, 1.33, 0.05, photons=4000, seed=3, threads=1, batch_photons=1000)
    b = halfspace_records(0.7, 1.33, 0.05, photons=4000, seed=3, threads=2, batch_photons=1000)
    assert a.photons == 4000 and np.array_equal(a.r, b.r) and np.array_equal(a.weight, b.weight)
    assert np.all(a.path >= a.r) and np.all((a.sin2_out >= 0) & (a.sin2_out <= 1))
    assert np.all(a.scatterings >= 1)  # the diffuse part: nothing leaves unscattered from a half-space


def test_a_half_space_without_absorption_is_refused():
    with pytest.raises(ConfigError, match="rho_ref"):
        halfspace_records(0.8, 1.4, 0.0, photons=100)


def test_scaled_radial_reflectance_equals_a_direct_run():
    """Lengths in 1/musp: a direct run at musp = 2 /mm binned at r = r*/musp gives the records' R*(r*) musp^2."""
    rho, g, musp = 0.05, 0.7, 2.0
    rec = halfspace_records(g, 1.33, rho, photons=30_000, seed=11, threads=1)
    edges_star = np.array([0.0, 0.5, 1.0, 2.0, 4.0])
    res = simulate(Layer(mua=rho * musp, mus=musp / (1 - g), g=g, n=1.33), photons=30_000, seed=12, threads=1,
                   r_edges=edges_star / musp, batch_photons=1000)
    idx = np.searchsorted(edges_star, rec.r, side="right") - 1
    area_star = math.pi * np.diff(edges_star**2)
    for j in range(4):
        w = rec.weight[idx == j]
        r_star = w.sum() / rec.photons / area_star[j]
        se = math.sqrt(np.sum(w * w)) / rec.photons / area_star[j]
        assert r_star * musp**2 == pytest.approx(res.R_r[j], abs=4 * math.hypot(se * musp**2, res.R_r_se[j]))
