"""PSF figures render (Agg, in memory) with the expected axes and the posterior band around the data."""

from __future__ import annotations

import io

import numpy as np
import pytest

from labrig.analysis.psf_fit import fit_psf, predict
from labrig.analysis.psf_models import get_model
from labrig.analysis.psf_profile import RadialProfile
from labrig.errors import InputError
from labrig.ui.figures_psf import corner_figure, profile_figure


@pytest.fixture(scope="module")
def fitted():
    m = get_model("dipole", n=1.4)
    r = np.geomspace(0.1, 8, 30)
    t = 1e4 * m.profile(r, [0.05, 1.5])
    s = 0.03 * t
    y = t + s * np.random.default_rng(0).standard_normal(r.size)
    y[-1] = -abs(y[-1])  # a non-positive bin: not drawn on the log axis, counted in the legend
    prof = RadialProfile(r, y, s, np.full(r.size, 10), channel="G")
    return prof, fit_psf(prof, m, seed=0), m


def test_predict_brackets_truth(fitted):
    prof, fit, m = fitted
    curves = predict(fit, m, prof.r_mm, n_draws=300)
    assert curves.shape == (300, prof.r_mm.size)
    lo, hi = np.percentile(curves, [0.5, 99.5], axis=0)
    truth = 1e4 * m.profile(prof.r_mm, [0.05, 1.5])
    assert np.mean((lo <= truth) & (truth <= hi)) > 0.9
    with pytest.raises(InputError, match="model"):
        predict(fit, get_model("exponential"), prof.r_mm)


def test_profile_and_corner_figures_render(fitted):
    prof, fit, m = fitted
    fig = profile_figure(prof, fit, m)
    assert len(fig.axes) == 2 and fig.axes[0].get_yscale() == "log"
    assert "not shown" in fig.axes[0].get_legend().get_texts()[-1].get_text()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    assert buf.getvalue()[:4] == b"\x89PNG"
    cf = corner_figure(fit, params=["mua", "musp", "jitter"])
    assert sum(a.get_visible() for a in cf.axes) == 6
    cf.savefig(io.BytesIO(), format="png")
    with pytest.raises(InputError, match="params"):
        corner_figure(fit, params=["nope"])
