"""labrig.psf_absolute: a radial profile in counts/s per pixel made absolute by the laser spot on the white standard."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from labrig.analysis.psf_profile import RadialProfile
from labrig.errors import ArchiveError
from labrig.psf_absolute import absolute_profile, fresnel_t_in


def test_fresnel_transmission_at_normal_incidence():
    assert fresnel_t_in(1.0) == 1.0
    assert fresnel_t_in(1.5) == pytest.approx(0.96)  # R = (0.5 / 2.5)^2 = 0.04
    assert fresnel_t_in(1.33) == pytest.approx(1 - (0.33 / 2.33) ** 2)


def test_absolute_profile_undoes_the_cameras_scale():
    """A known R(r) seen at sample power P through incident rate I (measured at the white's power P_w) and pixel
    area p^2: value = I (P / P_w) p^2 t_in R; absolute_profile gives R back, sigma scaled alike."""
    r = np.linspace(0.2, 3.0, 12)
    truth = np.exp(-r) / r
    inc, p_white, p_sample, pixel, n = 4.0e6, 0.02, 2.0, 0.1, 1.41
    k = inc * (p_sample / p_white) * pixel**2 * fresnel_t_in(n)
    prof = RadialProfile(r_mm=r, value=k * truth, sigma=0.01 * k * truth, n_pixels=np.full(r.size, 50), channel="G")
    cap = SimpleNamespace(name="c", per_frame={"laser_mw": [p_sample] * 3})
    out = absolute_profile(prof, cap, (inc, p_white), pixel_mm=pixel, n=n)
    assert out.units == "1/mm^2"
    np.testing.assert_allclose(out.value, truth, rtol=1e-12)
    np.testing.assert_allclose(out.sigma, 0.01 * truth, rtol=1e-12)


def test_a_capture_without_one_laser_power_is_refused():
    prof = RadialProfile(r_mm=np.array([1.0]), value=np.array([1.0]), sigma=np.array([0.1]),
                         n_pixels=np.array([9]), channel="G")
    for pf in ({}, {"laser_mw": [1.0, 2.0]}, {"laser_mw": [0.0]}):
        with pytest.raises(ArchiveError):
            absolute_profile(prof, SimpleNamespace(name="c", per_frame=pf), (1.0, 1.0), pixel_mm=0.1, n=1.4)
