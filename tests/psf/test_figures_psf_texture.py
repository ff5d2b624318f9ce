"""The profile figure's normalized residuals use the sigma the likelihood gave each bin, a texture's included."""

from __future__ import annotations

import dataclasses

import numpy as np

from labrig.analysis.psf_fit import fit_psf, predict
from labrig.analysis.psf_models import get_model
from labrig.analysis.psf_profile import RadialProfile
from labrig.ui.figures_psf import profile_figure


def test_residuals_are_normalized_by_the_texture_too():
    m = get_model("dipole", n=1.4)
    r = np.geomspace(0.2, 6, 20)
    t = 1e4 * m.profile(r, [0.05, 1.5])
    s = 0.01 * t
    y = t * (1 + 0.05 * np.random.default_rng(3).standard_normal(r.size))  # a 5 % texture, 5x the pixel noise
    plain = RadialProfile(r, y, s, np.full(r.size, 50), channel="G")
    k = np.full((r.size, r.size), 0.0)
    np.fill_diagonal(k, 0.05**2)
    textured = dataclasses.replace(plain, texture_rel_cov=k)
    fit = fit_psf(plain, m, seed=0)
    med = np.median(predict(fit, m, r, n_draws=400), axis=0)
    jit = float(fit.median[list(fit.param_names).index("jitter")])

    def shown(prof):
        return profile_figure(prof, fit, m).axes[1].lines[-1].get_ydata()

    np.testing.assert_allclose(shown(plain), (y - med) / np.sqrt(s**2 + (jit * med) ** 2), rtol=1e-9)
    np.testing.assert_allclose(shown(textured), (y - med) / np.sqrt(s**2 + (jit * med) ** 2 + (0.05 * y) ** 2),
                               rtol=1e-9)
    assert np.std(shown(textured)) < np.std(shown(plain))
