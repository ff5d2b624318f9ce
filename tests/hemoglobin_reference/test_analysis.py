"""The hemoglobin direction from two region means (issue 17, item 7), on synthetic skins with known truth: a uniform
change of blood is not turned by a per-channel blur, a non-uniform one is turned as the cumulant expansion says
(analysis/hemoglobin_reference.py, eq. 2), the glass's neutral density leaves the in-plane direction alone, and a
difference within the noise is a clear error."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN
from labrig.analysis.hemoglobin_reference import (
    N111,
    U1,
    U2,
    angle_deg,
    hemoglobin_reference,
    plane_angle_deg,
    plane_coordinates,
    region_density,
)
from labrig.errors import InputError

B_M = np.array([0.4353, 0.2577, 0.8626])
B_H = np.array([0.2049, 0.6730, 0.7107])
SIGMA_PX = (12.0, 5.0, 2.0)  # the dermis blur per channel (red the widest), pixels


def _maps(shape=(192, 256), seed=1):
    rng = np.random.default_rng(seed)
    z = gaussian_filter(rng.standard_normal(shape), 8.0)
    z /= z.std()
    c_h = 0.2 * np.exp(0.6 * z - 0.18)
    c_m = 0.25 + 0.1 * np.abs(gaussian_filter(rng.standard_normal(shape), 3.0)) / 0.05
    return c_m, c_h


def _image(c_m, c_h, shading=1.0, glass=1.0):
    """The density model with hemoglobin blurred per channel (dermis), melanin after the blur (epidermis)."""
    out = np.empty(c_h.shape + (3,))
    for c in range(3):
        out[..., c] = gaussian_filter(shading * np.exp(-c_h * B_H[c]), SIGMA_PX[c], mode="reflect")
        out[..., c] *= np.exp(-c_m * B_M[c]) * glass
    return out


def _ref(before, blanched, **kw):
    return hemoglobin_reference(region_density(before, name="before"), region_density(blanched, name="blanched"),
                                **kw)


def test_a_uniform_change_is_not_turned_by_the_blur() -> None:
    c_m, c_h = _maps()
    r = _ref(_image(c_m, c_h), _image(c_m, c_h - 0.05), glass=0.0)
    assert angle_deg(r.hemoglobin, B_H) < 1e-6
    np.testing.assert_allclose(r.difference, 0.05 * B_H, rtol=1e-9)


def test_a_scaled_change_is_turned_as_the_cumulant_expansion_says() -> None:
    """Eq. 2: <D_c> = b_c <c_H> - (b_c^2 / 2)(1 - rho_c) var(c_H), rho_c the share of the map's variance the
    blur passes; the turn is small but not zero, and the measured difference follows the prediction."""
    c_m, c_h = _maps()
    v = 0.3
    r = _ref(_image(c_m, c_h), _image(c_m, v * c_h), glass=0.0)
    xi = c_h - c_h.mean()
    rho = np.array([np.var(gaussian_filter(xi, s, mode="reflect")) / np.var(xi) for s in SIGMA_PX])
    first = B_H * (1 - v) * c_h.mean()
    correction = -(B_H ** 2 / 2) * (1 - rho) * np.var(c_h) * (1 - v * v)
    measured = r.difference - first
    np.testing.assert_allclose(measured, correction, rtol=0.25, atol=2e-5)
    assert 0.05 < angle_deg(r.hemoglobin, B_H) < 2.0


def test_the_glass_is_subtracted_and_its_neutral_part_never_turns_the_plane_direction() -> None:
    c_m, c_h = _maps()
    before = _image(c_m, c_h)
    blanched = _image(c_m, c_h - 0.05, glass=0.92)
    exact = _ref(before, blanched, glass=-math.log(0.92))
    assert angle_deg(exact.hemoglobin, B_H) < 1e-6 and not exact.warnings
    white = np.full((64, 64, 3), 0.92)
    measured = _ref(before, blanched, glass=region_density(white, name="glass"))
    assert angle_deg(measured.hemoglobin, B_H) < 1e-6
    none = _ref(before, blanched)  # the glass left in: the vector tilts towards (1, 1, 1), the plane angle stays
    assert angle_deg(none.hemoglobin, B_H) > 5
    assert abs(none.plane_angle_deg - plane_angle_deg(B_H)) < 1e-6
    assert any("no glass reference" in w for w in none.warnings)


def test_the_handle_is_the_app_convention_and_maps_back() -> None:
    c_m, c_h = _maps()
    r = _ref(_image(c_m, c_h), _image(c_m, c_h - 0.05), glass=0.0)
    p1, p2 = r.handle
    back = p1 * U1 + p2 * U2 + math.sqrt(1 - p1 * p1 - p2 * p2) * N111
    np.testing.assert_allclose(back, r.hemoglobin, atol=1e-12)
    assert plane_coordinates(B_H) == pytest.approx(r.handle, abs=1e-9)
    assert r.plane_angle_to(B_H) < 1e-6


def test_the_uncertainty_covers_a_noisy_measurement() -> None:
    c_m, c_h = _maps()
    rng = np.random.default_rng(3)
    errors, sigmas = [], []
    for _ in range(8):
        before = _image(c_m, c_h) * (1 + 0.05 * rng.standard_normal(c_h.shape + (3,)))
        blanched = _image(c_m, c_h - 0.02) * (1 + 0.05 * rng.standard_normal(c_h.shape + (3,)))
        r = _ref(before, blanched, glass=0.0)
        errors.append(angle_deg(r.hemoglobin, B_H))
        sigmas.append(r.sigma_deg)
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.4 * np.mean(sigmas) < rms < 2.5 * np.mean(sigmas), (rms, sigmas)


def test_a_difference_within_the_noise_is_a_clear_error() -> None:
    c_m, c_h = _maps()
    rng = np.random.default_rng(4)
    img = _image(c_m, c_h)
    with pytest.raises(InputError, match="too small against the noise") as exc:
        _ref(img * (1 + 0.05 * rng.standard_normal(img.shape)), img * (1 + 0.05 * rng.standard_normal(img.shape)),
             glass=0.0)
    assert "did not blanch" in str(exc.value) and exc.value.name == "blanched"


def test_swapped_captures_are_named() -> None:
    c_m, c_h = _maps()
    with pytest.raises(InputError, match="swapped"):
        _ref(_image(c_m, c_h - 0.05), _image(c_m, c_h), glass=0.0)


def test_a_direction_far_from_physical_is_a_warning() -> None:
    c_m, c_h = _maps()
    before = _image(c_m, c_h)
    # only green lightens: not blood (which lightens blue as much)
    blanched = before * np.exp([0.0, 0.08, 0.0])
    r = _ref(before, blanched, glass=0.0)
    assert any("far from physical" in w for w in r.warnings)
    assert r.angle_to(DEFAULT_HEMOGLOBIN) > 20


def test_bad_regions_are_named() -> None:
    img = np.ones((40, 50, 3))
    with pytest.raises(InputError, match="outside"):
        region_density(img, region=(0, 60, 0, 10))
    with pytest.raises(InputError, match="usable pixels"):
        region_density(img, region=(0, 10, 0, 10))
    with pytest.raises(InputError, match="different regions"):
        hemoglobin_reference(region_density(img), region_density(img, region=(0, 40, 0, 49)))
