"""Synthetic scenes for the translucency tests: power-law textures and skin rendered with a known PSF."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from labrig.analysis import deconvolution as D
from labrig.analysis import translucency as T

SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)


def powerlaw(shape: tuple[int, int], beta: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std periodic texture with power spectrum ~ f^-beta (random phases)."""
    fy = np.fft.fftfreq(shape[0])
    fx = np.fft.rfftfreq(shape[1])
    f = np.hypot(fy[:, None], fx[None, :])
    f[0, 0] = 1.0
    amp = f ** (-beta / 2)
    amp[0, 0] = 0.0
    ph = rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)
    x = np.fft.irfft2(amp * ph, s=shape)
    return (x - x.mean()) / x.std()


def latent_maps(shape: tuple[int, int], rng: np.random.Generator):
    c_m = 0.5 + 0.15 * powerlaw(shape, 3.0, rng)
    c_h = 0.4 + 0.10 * powerlaw(shape, 3.0, rng)
    c_s = 0.2 + 0.10 * powerlaw(shape, 3.5, rng)
    return c_m, c_h, c_s


def render(maps, psf, pixel_mm: float, B: np.ndarray = T.B_DEFAULT) -> np.ndarray:
    """The component forward model: melanin unblurred; hemoglobin and shading (linear) blurred per channel."""
    c_m, c_h, c_s = maps
    tr = T.as_transfers(psf)
    s, _ = D.change_psf(np.exp(-c_s), [None] * 3, list(tr), pixel_mm, noise=0.0)
    out = np.empty(c_m.shape + (3,))
    for k in range(3):
        h, _ = D.change_psf(np.exp(-c_h * B[k, 1]), [None], [tr[k]], pixel_mm, noise=0.0)
        out[..., k] = np.exp(-c_m * B[k, 0]) * h[0] * s[k]
    return out


def render_plain(latent_rgb: np.ndarray, psf, pixel_mm: float) -> np.ndarray:
    """Each channel of a latent RGB image blurred by its channel's PSF (the plain method's forward model)."""
    tr = T.as_transfers(psf)
    out = np.empty_like(latent_rgb)
    for k in range(3):
        out[..., k] = D.change_psf(latent_rgb[..., k], [None], [tr[k]], pixel_mm, noise=0.0)[0][0]
    return out


def rel_rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.mean(np.abs(b)))


@pytest.fixture
def scenes() -> SimpleNamespace:
    return SimpleNamespace(powerlaw=powerlaw, latent_maps=latent_maps, render=render, render_plain=render_plain,
                           rel_rms=rel_rms, SKIN1=SKIN1)


@pytest.fixture(autouse=True)
def _fresh_cache():
    D.clear_cache()
    yield
    D.clear_cache()
