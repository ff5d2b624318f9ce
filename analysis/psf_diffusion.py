"""Diffusion models of a semi-infinite medium and a slab: the dipole (Farrell, Patterson & Wilson 1992;
Jensen et al. 2001) and the multipole (Donner & Jensen 2005), with the dipole's closed forms.

Split from :mod:`labrig.analysis.psf_models` (which re-exports everything here; see its references).
"""

from __future__ import annotations

import abc
import math

import numpy as np
from numpy.typing import ArrayLike
from scipy import optimize

from labrig.analysis.psf_base import PSFModel, check_index
from labrig.errors import InputError

__all__ = ["fresnel_fdr", "dipole_A", "dipole_total", "invert_dipole", "DipoleModel", "MultipoleModel"]


def fresnel_fdr(n: float) -> float:
    """Diffuse Fresnel reflectance of the boundary seen from inside, for relative index ``n >= 1``.

    Fdr = -1.440/n^2 + 0.710/n + 0.668 + 0.0636 n (Egan & Hilgeman fit, as in Jensen et al. 2001 eq. 6).
    """
    n = check_index(n)
    return -1.440 / n**2 + 0.710 / n + 0.668 + 0.0636 * n


def dipole_A(n: float) -> float:
    """Boundary mismatch factor A = (1 + Fdr)/(1 - Fdr) (Jensen et al. 2001, after eq. 5)."""
    fdr = fresnel_fdr(n)
    return (1.0 + fdr) / (1.0 - fdr)


def dipole_total(alpha_p: ArrayLike, n: float = 1.4) -> np.ndarray:
    """Total diffuse reflectance of the dipole as a function of the reduced albedo alpha' = musp/(mua+musp).

    Rd = (alpha'/2) (1 + exp(-(4/3) A sqrt(3(1-alpha')))) exp(-sqrt(3(1-alpha')))  (Jensen et al. 2001 eq. 7).
    """
    a = np.asarray(alpha_p, dtype=float)
    A = dipole_A(n)
    q = np.sqrt(3.0 * (1.0 - a))
    return 0.5 * a * (1.0 + np.exp(-4.0 / 3.0 * A * q)) * np.exp(-q)


def invert_dipole(Rd: float, ld_mm: float, n: float = 1.4) -> tuple[float, float]:
    """Optical coefficients (mua, musp) in 1/mm from total reflectance ``Rd`` and diffusion length ``ld``.

    Solves the monotone closed form Rd(alpha') (Jensen et al. 2001 eq. 7) for alpha', then
    sigma_t' = 1/(ld sqrt(3(1-alpha'))), musp = alpha' sigma_t', mua = sigma_t' - musp
    (docs/physics.md §3, "Inversion"); ld = 1/sigma_tr.

    Parameters
    ----------
    Rd : total diffuse reflectance, in (0, Rd(alpha'=1)).
    ld_mm : diffusion length 1/sigma_tr in mm, > 0.
    n : refractive index of the sample (ambient 1).

    Returns
    -------
    (mua, musp) : floats, 1/mm.
    """
    Rd = float(Rd)
    ld_mm = float(ld_mm)
    rd_max = float(dipole_total(1.0 - 1e-15, n))
    if not (math.isfinite(Rd) and 0.0 < Rd < rd_max):
        raise InputError(f"Rd must be in (0, {rd_max:.4f}) for n={n}, got {Rd}", name="Rd")
    if not (math.isfinite(ld_mm) and ld_mm > 0.0):
        raise InputError(f"diffusion length must be positive and finite (mm), got {ld_mm}", name="ld_mm")
    alpha = optimize.brentq(lambda a: float(dipole_total(a, n)) - Rd, 1e-12, 1.0 - 1e-15, xtol=1e-15,
                            rtol=1e-14)
    sig_t = 1.0 / (ld_mm * math.sqrt(3.0 * (1.0 - alpha)))
    musp = alpha * sig_t
    return sig_t - musp, musp


class _PoleModel(PSFModel):
    """Sum of diffusion point sources at signed depths z_i with signs c_i (shared by dipole and multipole).

    One source term (1/4pi) z (1+sigma_tr d) exp(-sigma_tr d)/d^3, d = sqrt(r^2+z^2) (Farrell 1992 eq. 9
    flux form) has plane integral exp(-sigma_tr |z|)/2 sign(z) and 2-D Fourier transform
    exp(-|z| sqrt(sigma_tr^2 + (2 pi f)^2))/2 sign(z) (derived: the term is -(1/2pi) d/dz of the Yukawa
    potential exp(-sigma d)/d, whose planar transform is 2 pi exp(-|z| k)/k, k = sqrt(sigma^2+(2 pi f)^2)).
    """

    param_names = ("mua", "musp")
    bounds = ((1e-4, 10.0), (0.05, 100.0))

    def __init__(self, *, n: float = 1.4, beam_waist_mm: float = 0.0) -> None:
        super().__init__(beam_waist_mm=beam_waist_mm)
        self.n = check_index(n)
        self.A = dipole_A(self.n)
        self.settings["n"] = self.n

    @abc.abstractmethod
    def _poles(self, mua: np.ndarray, musp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depths z (stacked on a new first axis) and signs (+1 real, -1 image) of the sources."""

    def _common(self, mua: np.ndarray, musp: np.ndarray):
        sig_t = mua + musp
        alpha = musp / sig_t
        sig_tr = np.sqrt(3.0 * mua * sig_t)  # sigma_tr = sqrt(3 mua sigma_t') (docs/physics.md §3)
        return alpha, sig_tr

    def _profile0(self, r, p):
        mua, musp = p
        alpha, sig = self._common(mua, musp)
        z, c = self._poles(mua, musp)
        r2 = r * r
        out = 0.0
        for zi, ci in zip(z, c, strict=True):
            d = np.sqrt(r2 + zi * zi)
            # R = alpha'/(4 pi) sum_i c_i z_i (1 + sig_tr d_i) exp(-sig_tr d_i)/d_i^3 (Jensen 2001 eq. 5)
            out = out + ci * zi * (1.0 + sig * d) * np.exp(-sig * d) / (d * d * d)
        return alpha / (4.0 * np.pi) * out

    def _total0(self, p):
        mua, musp = p
        alpha, sig = self._common(mua, musp)
        z, c = self._poles(mua, musp)
        out = 0.0
        for zi, ci in zip(z, c, strict=True):
            out = out + ci * np.sign(zi) * np.exp(-sig * np.abs(zi))
        return 0.5 * alpha * out

    def _transfer0(self, f, p):
        mua, musp = p
        alpha, sig = self._common(mua, musp)
        z, c = self._poles(mua, musp)
        k = np.sqrt(sig * sig + (2.0 * np.pi * f) ** 2)
        num = 0.0
        den = 0.0
        for zi, ci in zip(z, c, strict=True):
            s = ci * np.sign(zi)
            num = num + s * np.exp(-np.abs(zi) * k)
            den = den + s * np.exp(-np.abs(zi) * sig)
        return num / den

    def _encircled0(self, rho, p):
        # 2 pi int_0^rho (1/4pi) z(1+s d)e^{-s d}/d^3 r dr = (z/2)[e^{-s|z|}/|z| - e^{-s D}/D],
        # D = sqrt(rho^2 + z^2) (antiderivative: d/dd(-e^{-s d}/d) = (1+s d)e^{-s d}/d^2, r dr = d dd)
        mua, musp = p
        alpha, sig = self._common(mua, musp)
        z, c = self._poles(mua, musp)
        num = 0.0
        den = 0.0
        for zi, ci in zip(z, c, strict=True):
            D = np.sqrt(rho * rho + zi * zi)
            az = np.abs(zi)
            num = num + ci * zi / 2.0 * (np.exp(-sig * az) / az - np.exp(-sig * D) / D)
            den = den + ci * np.sign(zi) * np.exp(-sig * az) / 2.0
        return num / den

    def core_scale(self, theta):
        t = self.check_theta(theta)
        return float(1.0 / (t[..., 0] + t[..., 1]).max())

    def sigma_tr(self, theta: ArrayLike) -> np.ndarray | float:
        """Effective attenuation sigma_tr = sqrt(3 mua (mua+musp)) in 1/mm."""
        t = self.check_theta(theta)
        out = np.sqrt(3.0 * t[..., 0] * (t[..., 0] + t[..., 1]))
        return float(out) if out.ndim == 0 else out


class DipoleModel(_PoleModel):
    """Diffusion dipole with index mismatch (Farrell et al. 1992; Jensen et al. 2001).

    Real source at z_r = 1/sigma_t', image at z_v = z_r (1 + 4A/3) (= z_r + 4AD), both contributing
    with the same sign in the flux form of the reflectance.
    """

    name = "dipole"

    def _poles(self, mua, musp):
        zr = 1.0 / (mua + musp)
        zv = zr * (1.0 + 4.0 * self.A / 3.0)  # z_v = z_r + 4AD, D = 1/(3 sigma_t') (docs/physics.md §3)
        return (zr, zv), (1.0, 1.0)


class MultipoleModel(_PoleModel):
    """Multipole for a slab of thickness d (Donner & Jensen 2005, eqs. 11-12).

    Pairs i = -N..N: real z_r,i = 2i(d + 2 z_b) + l, image z_v,i = 2i(d + 2 z_b) - l - 2 z_b, with
    l = 1/sigma_t', z_b = 2AD; R sums c z (1+s d)e^{-s d}/d^3 over reals minus images. For d -> inf only
    i = 0 survives and it equals the dipole (z_v,0 = -(l + 2 z_b), the dipole's image mirrored).
    """

    name = "multipole"

    def __init__(self, *, n: float = 1.4, thickness_mm: float = 1.0, n_pairs: int = 3,
                 beam_waist_mm: float = 0.0) -> None:
        super().__init__(n=n, beam_waist_mm=beam_waist_mm)
        d = float(thickness_mm)
        if not math.isfinite(d) or d <= 0:
            raise InputError(f"slab thickness must be > 0 mm, got {thickness_mm}", name="thickness_mm")
        if int(n_pairs) != n_pairs or n_pairs < 0 or n_pairs > 50:
            raise InputError(f"n_pairs must be an integer in [0, 50], got {n_pairs}", name="n_pairs")
        self.thickness_mm = d
        self.n_pairs = int(n_pairs)
        self.settings.update(thickness_mm=d, n_pairs=self.n_pairs)

    def _poles(self, mua, musp):
        ell = 1.0 / (mua + musp)
        zb = 2.0 * self.A * ell / 3.0  # z_b = 2AD, D = l/3
        zs, cs = [], []
        for i in range(-self.n_pairs, self.n_pairs + 1):
            base = 2.0 * i * (self.thickness_mm + 2.0 * zb)
            zs.append(base + ell)
            cs.append(1.0)
            zs.append(base - ell - 2.0 * zb)
            cs.append(-1.0)
        return tuple(zs), tuple(cs)
