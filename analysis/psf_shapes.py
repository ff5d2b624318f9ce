"""Empirical shape models of the PSF: sum of Gaussians (d'Eon & Luebke 2007), normalized diffusion
(Christensen & Burley 2015) and an exponential tail.

Split from :mod:`labrig.analysis.psf_models` (which re-exports everything here; see its references).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from labrig.analysis.psf_base import PSFModel
from labrig.errors import InputError

__all__ = ["SOG_VARIANCES_MM2", "SOG_WEIGHTS", "SumOfGaussiansModel", "NormalizedDiffusionModel",
           "ExponentialModel"]

# d'Eon & Luebke 2007 (GPU Gems 3 ch. 14) skin profile: variances in mm^2 and weights per RGB channel.
SOG_VARIANCES_MM2 = (0.0064, 0.0484, 0.187, 0.567, 1.99, 7.41)
SOG_WEIGHTS = {
    "R": (0.233, 0.100, 0.118, 0.113, 0.358, 0.078),
    "G": (0.455, 0.336, 0.198, 0.007, 0.004, 0.0),
    "B": (0.649, 0.344, 0.0, 0.007, 0.0, 0.0),
}


class SumOfGaussiansModel(PSFModel):
    """Sum of Gaussians R(r) = Rd sum_i w_i G(v_i scale^2, r), G(v, r) = exp(-r^2/2v)/(2 pi v).

    Weights and variances default to d'Eon & Luebke (2007) for ``channel``; they are normalized to sum 1,
    so ``Rd`` is the total. A Gaussian beam adds w^2/4 to every variance (closed form).
    """

    name = "sog"
    param_names = ("Rd", "scale")
    bounds = ((1e-4, 1.0), (0.05, 20.0))
    scale_param = "Rd"

    def __init__(self, *, channel: str = "R", weights: ArrayLike | None = None,
                 variances_mm2: ArrayLike | None = None, beam_waist_mm: float = 0.0) -> None:
        super().__init__(beam_waist_mm=beam_waist_mm)
        ch = str(channel).upper()
        if weights is None:
            if ch not in SOG_WEIGHTS:
                raise InputError(f"channel must be 'R', 'G' or 'B', got {channel!r}", name="channel")
            weights = SOG_WEIGHTS[ch]
        v = np.asarray(SOG_VARIANCES_MM2 if variances_mm2 is None else variances_mm2, dtype=float)
        w = np.asarray(weights, dtype=float)
        if v.ndim != 1 or w.shape != v.shape or v.size == 0:
            raise InputError(f"weights {w.shape} and variances {v.shape} must be 1-D of equal length",
                             name="weights")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
            raise InputError("weights must be finite, >= 0, not all zero", name="weights")
        if not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise InputError("variances must be finite and > 0 (mm^2)", name="variances_mm2")
        keep = w > 0
        self.weights = w[keep] / w.sum()
        self.variances = v[keep]
        self.settings.update(channel=ch, weights=self.weights.tolist(), variances_mm2=self.variances.tolist())

    def _vars(self, scale):
        return self.variances * scale**2 + self.beam_waist_mm**2 / 4.0

    def profile(self, r_mm, theta):
        r = self._check_r(r_mm)
        t = self.check_theta(theta)
        Rd, sc = self._split(t, 2)
        v = self._vars(sc)  # (..., 1, g)
        g = np.exp(-(r[:, None] ** 2) / (2.0 * v)) / (2.0 * np.pi * v)
        return Rd[..., 0] * np.sum(self.weights * g, axis=-1)

    def _profile0(self, r, p):  # used by the generic helpers only with beam 0
        Rd, sc = p
        v = self.variances * (sc[..., None] ** 2)
        g = np.exp(-(r[:, None] ** 2) / (2.0 * v)) / (2.0 * np.pi * v)
        return Rd * np.sum(self.weights * g, axis=-1)

    def _total0(self, p):
        return p[0] * 1.0

    def _transfer0(self, f, p):
        _, sc = p
        # FT of G(v, r): exp(-2 pi^2 v f^2)
        out = 0.0
        for wi, vi in zip(self.weights, self.variances, strict=True):
            out = out + wi * np.exp(-2.0 * np.pi**2 * vi * sc**2 * f**2)
        return out

    def encircled(self, rho_mm, theta):
        rho = self._check_r(rho_mm)
        t = self.check_theta(theta)
        _, sc = self._split(t, 2)
        v = self._vars(sc)
        return np.sum(self.weights * (1.0 - np.exp(-(rho[:, None] ** 2) / (2.0 * v))), axis=-1)

    def core_scale(self, theta):
        t = self.check_theta(theta)
        return float(math.sqrt(self.variances.min()) * np.min(t[..., 1]))


class NormalizedDiffusionModel(PSFModel):
    """Christensen & Burley (2015): R(r) = A (e^{-r/d} + e^{-r/(3d)})/(8 pi d r), d = ell_mm (= l/s).

    Plane integral A; transfer (Hankel transform of e^{-r/d}/r is 1/sqrt(d^-2 + (2 pi f)^2)):
    H(f) = [1/sqrt(1+(2 pi f d)^2) + 3/sqrt(1+(6 pi f d)^2)]/4.
    """

    name = "normalized_diffusion"
    param_names = ("A", "ell_mm")
    bounds = ((1e-4, 1.0), (1e-3, 50.0))
    scale_param = "A"

    def _profile0(self, r, p):
        A, d = p
        rs = np.maximum(r, 1e-12 * d)
        return A * (np.exp(-rs / d) + np.exp(-rs / (3.0 * d))) / (8.0 * np.pi * d * rs)

    def _total0(self, p):
        return p[0] * 1.0

    def _transfer0(self, f, p):
        _, d = p
        k = 2.0 * np.pi * f * d
        return 0.25 * (1.0 / np.sqrt(1.0 + k * k) + 3.0 / np.sqrt(1.0 + 9.0 * k * k))

    def _encircled0(self, rho, p):
        _, d = p
        # 2 pi int_0^rho r R dr / A = [ (1 - e^{-rho/d}) + 3 (1 - e^{-rho/3d}) ] / 4
        return 0.25 * ((1.0 - np.exp(-rho / d)) + 3.0 * (1.0 - np.exp(-rho / (3.0 * d))))

    def core_scale(self, theta):
        t = self.check_theta(theta)
        return float(np.min(t[..., 1]))


class ExponentialModel(PSFModel):
    """Empirical exponential tail R(r) = A exp(-r/ell)/(2 pi ell^2) (plane integral A).

    Transfer: 2 pi int r e^{-r/l} J0(2 pi f r) dr / (2 pi l^2) = (1 + (2 pi f l)^2)^{-3/2}.
    """

    name = "exponential"
    param_names = ("A", "ell_mm")
    bounds = ((1e-4, 1.0), (1e-3, 50.0))
    scale_param = "A"

    def _profile0(self, r, p):
        A, ell = p
        return A * np.exp(-r / ell) / (2.0 * np.pi * ell * ell)

    def _total0(self, p):
        return p[0] * 1.0

    def _transfer0(self, f, p):
        _, ell = p
        return (1.0 + (2.0 * np.pi * f * ell) ** 2) ** -1.5

    def _encircled0(self, rho, p):
        _, ell = p
        x = rho / ell
        return 1.0 - (1.0 + x) * np.exp(-x)  # int_0^x u e^{-u} du

    def core_scale(self, theta):
        t = self.check_theta(theta)
        return float(np.min(t[..., 1]))
