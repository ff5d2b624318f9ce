"""The Kienle-Patterson (1997) diffusion model: fluence plus flux, the fair diffusion baseline.

Farrell's dipole (:class:`labrig.analysis.psf_models.DipoleModel`) takes the reflectance to be the net
diffuse flux j = -D dphi/dz through the surface. What leaves the surface is the outgoing radiance
transmitted by the boundary, integrated over the hemisphere; with the P1 radiance
L = phi/(4 pi) + 3 j cos(theta)/(4 pi) that is (Kienle & Patterson 1997, JOSA A 14:246, eq. 8; Haskell et
al. 1994, JOSA A 11:2727)

    R(r) = C1 phi(r, 0) + C2 j(r),
    C1 = 1/2 int_0^1 (1 - R_F(mu)) mu dmu = (1 - R_phi)/4,   C2 = 3/2 int_0^1 (1 - R_F(mu)) mu^2 dmu = (1 - R_j)/2,

R_F the unpolarized Fresnel reflectance seen from inside, R_phi = int 2 mu R_F dmu, R_j = int 3 mu^2 R_F dmu.
The same integrals give the extrapolated boundary: A = (1 + R_eff)/(1 - R_eff),
R_eff = (R_phi + R_j)/(2 - R_phi + R_j) (Haskell et al. 1994, eqs. 17-19), z_b = 2 A D. Sources: a real
one at z0 = 1/mu_t' and an image at -(z0 + 2 z_b) of strength alpha' = musp/mu_t', D = 1/(3 mu_t')
(the conventions of this project's dipole, docs/physics.md §3), so the two models differ only by the
fluence term and the exact Fresnel integrals. For index matching C1 = 1/4, C2 = 1/2: the outgoing
partial current phi/4 + j/2.

Parameters ``(mua, musp)`` in 1/mm; settings ``n`` (sample index, ambient 1), ``beam_waist_mm``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from labrig.analysis.psf_models import PSFModel, check_index, gauss_legendre

__all__ = ["KienlePattersonModel", "boundary_integrals"]


def _fresnel_unpolarized(n: float, mu: np.ndarray) -> np.ndarray:
    """Reflectance from inside a medium of index n (towards index 1) at inside cosine mu; 1 beyond the
    critical angle (Fresnel equations, Hecht, Optics 4th ed., eqs. 4.42-4.43, averaged)."""
    sin_t = n * np.sqrt(np.clip(1.0 - mu * mu, 0.0, 1.0))
    tir = sin_t >= 1.0
    cos_t = np.sqrt(np.clip(1.0 - sin_t * sin_t, 0.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rs = (n * mu - cos_t) / (n * mu + cos_t)
        rp = (mu - n * cos_t) / (mu + n * cos_t)
    return np.where(tir, 1.0, 0.5 * (rs * rs + rp * rp))


@lru_cache(maxsize=64)
def boundary_integrals(n: float) -> tuple[float, float, float, float]:
    """(C1, C2, A, R_eff) of Kienle & Patterson 1997 / Haskell et al. 1994 for sample index n (ambient 1).

    The integrals over mu are split at the critical cosine (beyond it R_F = 1) and done by 200-point
    Gauss-Legendre on each side.
    """
    n = check_index(n)
    x, w = gauss_legendre(200)
    mu_c = math.sqrt(max(0.0, 1.0 - 1.0 / (n * n)))  # critical cosine: mu < mu_c is totally reflected
    r_phi = mu_c**2  # int_0^mu_c 2 mu dmu
    r_j = mu_c**3  # int_0^mu_c 3 mu^2 dmu
    mu = mu_c + (1.0 - mu_c) * x
    rf = _fresnel_unpolarized(n, mu)
    r_phi += float(np.sum(2.0 * mu * rf * w) * (1.0 - mu_c))
    r_j += float(np.sum(3.0 * mu * mu * rf * w) * (1.0 - mu_c))
    r_eff = (r_phi + r_j) / (2.0 - r_phi + r_j)
    return (1.0 - r_phi) / 4.0, (1.0 - r_j) / 2.0, (1.0 + r_eff) / (1.0 - r_eff), r_eff


class KienlePattersonModel(PSFModel):
    """Fluence-plus-flux diffusion reflectance of a semi-infinite medium (Kienle & Patterson 1997)."""

    name = "kienle_patterson"
    param_names = ("mua", "musp")
    bounds = ((1e-4, 10.0), (0.05, 100.0))

    def __init__(self, *, n: float = 1.4, beam_waist_mm: float = 0.0) -> None:
        super().__init__(beam_waist_mm=beam_waist_mm)
        self.n = check_index(n)
        self.C1, self.C2, self.A, self.R_eff = boundary_integrals(self.n)
        self.settings["n"] = self.n

    def _geom(self, mua, musp):
        mut = mua + musp
        alpha = musp / mut
        D = 1.0 / (3.0 * mut)
        sig = np.sqrt(3.0 * mua * mut)  # mu_eff = sqrt(mua / D)
        z0 = 1.0 / mut
        zv = z0 + 4.0 * self.A * D  # z0 + 2 z_b
        return alpha, D, sig, z0, zv

    def _profile0(self, r, p):
        alpha, D, sig, z0, zv = self._geom(*p)
        r2 = r * r
        r1 = np.sqrt(r2 + z0 * z0)
        rv = np.sqrt(r2 + zv * zv)
        e1 = np.exp(-sig * r1)
        ev = np.exp(-sig * rv)
        phi = (e1 / r1 - ev / rv) / (4.0 * np.pi * D)  # fluence at z = 0 (KP 1997 eq. 4 form)
        j = (z0 * (1.0 + sig * r1) * e1 / r1**3 + zv * (1.0 + sig * rv) * ev / rv**3) / (4.0 * np.pi)
        return alpha * (self.C1 * phi + self.C2 * j)

    def _parts_total(self, p):
        alpha, D, sig, z0, zv = self._geom(*p)
        phi = (np.exp(-sig * z0) - np.exp(-sig * zv)) / (2.0 * D * sig)  # 2 pi int e^{-s d}/d r dr
        j = 0.5 * (np.exp(-sig * z0) + np.exp(-sig * zv))
        return alpha, phi, j

    def _total0(self, p):
        alpha, phi, j = self._parts_total(p)
        return alpha * (self.C1 * phi + self.C2 * j)

    def _transfer0(self, f, p):
        alpha, D, sig, z0, zv = self._geom(*p)
        k = np.sqrt(sig * sig + (2.0 * np.pi * f) ** 2)
        # planar transforms: e^{-s d}/d -> 2 pi e^{-|z| k}/k; the flux term -> e^{-|z| k}/2 (psf_models)
        num = self.C1 * (np.exp(-z0 * k) - np.exp(-zv * k)) / (2.0 * D * k) \
            + self.C2 * 0.5 * (np.exp(-z0 * k) + np.exp(-zv * k))
        den = self.C1 * (np.exp(-z0 * sig) - np.exp(-zv * sig)) / (2.0 * D * sig) \
            + self.C2 * 0.5 * (np.exp(-z0 * sig) + np.exp(-zv * sig))
        return num / den

    def _encircled0(self, rho, p):
        alpha, D, sig, z0, zv = self._geom(*p)
        d0 = np.sqrt(rho * rho + z0 * z0)
        dv = np.sqrt(rho * rho + zv * zv)
        # 2 pi int_0^rho e^{-s d}/d r dr = (2 pi / s)(e^{-s |z|} - e^{-s D}); flux part as in psf_models
        phi = ((np.exp(-sig * z0) - np.exp(-sig * d0)) - (np.exp(-sig * zv) - np.exp(-sig * dv))) / (2.0 * D * sig)
        j = 0.5 * ((np.exp(-sig * z0) - z0 * np.exp(-sig * d0) / d0) + (np.exp(-sig * zv) - zv * np.exp(-sig * dv) / dv))
        _, phit, jt = self._parts_total(p)
        return (self.C1 * phi + self.C2 * j) / (self.C1 * phit + self.C2 * jt)

    def core_scale(self, theta: ArrayLike) -> float:
        t = self.check_theta(theta)
        return float(1.0 / (t[..., 0] + t[..., 1]).max())
