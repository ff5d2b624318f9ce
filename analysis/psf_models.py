"""Radial point-spread-function (PSF) models of subsurface scattering.

A PSF model gives the diffuse reflectance ``R(r)`` around a point of incident light, in 1/mm^2 per unit
incident power: its plane integral ``2*pi*int R(r) r dr`` is the total diffuse reflectance. Every model
also gives the normalized 2-D Fourier transform (``H(0) = 1``, frequency in cycles/mm) and a pixel
kernel for the translucency tools.

Models (``get_model(name, **settings)``):

``"dipole"``
    Diffusion dipole with refractive-index mismatch (Farrell, Patterson & Wilson 1992; Jensen et al.
    2001). Parameters ``(mua, musp)`` in 1/mm. Settings ``n`` (sample index, ambient 1), ``beam_waist_mm``.
``"multipole"``
    Thin-slab multipole (Donner & Jensen 2005). Parameters ``(mua, musp)``; settings ``n``,
    ``thickness_mm``, ``n_pairs``, ``beam_waist_mm``.
``"sog"``
    Sum of Gaussians with the d'Eon & Luebke (2007) skin table as fixed weights and variances per
    channel. Parameters ``(Rd, scale)``: the total reflectance and a factor on every Gaussian's *width*
    (variances scale by ``scale**2``). Settings ``channel`` ("R", "G", "B"), optional ``weights`` and
    ``variances_mm2`` overriding the table, ``beam_waist_mm``.
``"normalized_diffusion"``
    Christensen & Burley (2015). Parameters ``(A, ell_mm)`` where ``ell_mm`` is the shape length
    ``l/s`` of the paper (the paper's ``l`` and ``s`` enter only through their ratio).
``"exponential"``
    Empirical exponential tail ``R = A exp(-r/ell)/(2 pi ell^2)``. Parameters ``(A, ell_mm)``.
``"kienle_patterson"``
    Fluence-plus-flux diffusion (Kienle & Patterson 1997), :mod:`labrig.analysis.psf_kp`. Parameters
    ``(mua, musp)``; settings ``n``, ``beam_waist_mm``.
``"mc"``
    Exact transport: one Monte Carlo run per (g, n) scaled to any (mua, musp),
    :mod:`labrig.analysis.psf_mc`. Parameters ``(mua, musp)``; settings ``g``, ``n``, ``detection``
    ("camera" or "flux"), ``table`` ("fit" or "world"), ``beam_waist_mm``.

Every model accepts ``beam_waist_mm``: the 1/e^2 intensity radius ``w`` of a Gaussian laser beam the
pencil-beam response is convolved with. In the frequency domain this multiplies the transfer function
by ``exp(-pi^2 w^2 f^2 / 2)``; in profile space it is evaluated by a radial Gaussian convolution
(quadrature with the exponentially scaled Bessel function ``i0e``).

Shapes: ``theta`` has shape ``(k,)`` for one parameter vector or ``(..., k)`` for an ensemble;
``r_mm`` and ``f_per_mm`` have shape ``(m,)`` (or any shape for ``transfer``); results have shape
``(..., m)``.

References
----------
.. [1] T. J. Farrell, M. S. Patterson, B. Wilson, "A diffusion theory model of spatially resolved,
   steady-state diffuse reflectance ...", Med. Phys. 19:879 (1992).
.. [2] H. W. Jensen, S. R. Marschner, M. Levoy, P. Hanrahan, "A practical model for subsurface light
   transport", SIGGRAPH 2001.
.. [3] C. Donner, H. W. Jensen, "Light diffusion in multi-layered translucent materials", SIGGRAPH 2005.
.. [4] E. d'Eon, D. Luebke, "Advanced techniques for realistic real-time skin rendering", GPU Gems 3,
   ch. 14 (2007).
.. [5] P. H. Christensen, B. Burley, "Approximate reflectance profiles for efficient subsurface
   scattering", Pixar Technical Memo 15-04 (2015).
"""

from __future__ import annotations

import abc
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import optimize, special

from labrig.errors import InputError

__all__ = [
    "PSFModel",
    "DipoleModel",
    "MultipoleModel",
    "SumOfGaussiansModel",
    "NormalizedDiffusionModel",
    "ExponentialModel",
    "get_model",
    "model_names",
    "transfer_grid",
    "fresnel_fdr",
    "dipole_A",
    "dipole_total",
    "invert_dipole",
    "SOG_VARIANCES_MM2",
    "SOG_WEIGHTS",
]

# d'Eon & Luebke 2007 (GPU Gems 3 ch. 14) skin profile: variances in mm^2 and weights per RGB channel.
SOG_VARIANCES_MM2 = (0.0064, 0.0484, 0.187, 0.567, 1.99, 7.41)
SOG_WEIGHTS = {
    "R": (0.233, 0.100, 0.118, 0.113, 0.358, 0.078),
    "G": (0.455, 0.336, 0.198, 0.007, 0.004, 0.0),
    "B": (0.649, 0.344, 0.0, 0.007, 0.0, 0.0),
}

_GL_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1]."""
    if n not in _GL_CACHE:
        x, w = np.polynomial.legendre.leggauss(n)
        _GL_CACHE[n] = ((x + 1.0) / 2.0, w / 2.0)
    return _GL_CACHE[n]


# ---------------------------------------------------------------------------------------------------------
# Fresnel boundary term and closed forms of the dipole
# ---------------------------------------------------------------------------------------------------------


def fresnel_fdr(n: float) -> float:
    """Diffuse Fresnel reflectance of the boundary seen from inside, for relative index ``n >= 1``.

    Fdr = -1.440/n^2 + 0.710/n + 0.668 + 0.0636 n (Egan & Hilgeman fit, as in Jensen et al. 2001 eq. 6).
    """
    n = _check_index(n)
    return -1.440 / n**2 + 0.710 / n + 0.668 + 0.0636 * n


def dipole_A(n: float) -> float:
    """Boundary mismatch factor A = (1 + Fdr)/(1 - Fdr) (Jensen et al. 2001, after eq. 5)."""
    fdr = fresnel_fdr(n)
    return (1.0 + fdr) / (1.0 - fdr)


def _check_index(n: float) -> float:
    try:
        n = float(n)
    except (TypeError, ValueError) as err:
        raise InputError(f"refractive index must be a number, got {n!r}", name="n") from err
    if not math.isfinite(n) or n < 1.0 or n > 3.0:
        raise InputError(f"refractive index must be in [1, 3] (sample/ambient), got {n}; pass e.g. n=1.4",
                         name="n")
    return n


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


# ---------------------------------------------------------------------------------------------------------
# Base class
# ---------------------------------------------------------------------------------------------------------


class PSFModel(abc.ABC):
    """A radially symmetric PSF model with named parameters and stated prior bounds.

    Attributes
    ----------
    name : model name as accepted by :func:`get_model`.
    param_names : names of the entries of ``theta``, in order.
    bounds : prior bounds ``((low, high), ...)`` per parameter, in the parameter's units.
    scale_param : name of the parameter that only scales the profile (fits with a free amplitude fix it),
        or None when every parameter changes the shape.
    settings : the settings the model was made with (JSON-serialisable).
    beam_waist_mm : 1/e^2 radius of the Gaussian beam the pencil-beam response is convolved with.
    """

    name: str = ""
    param_names: tuple[str, ...] = ()
    bounds: tuple[tuple[float, float], ...] = ()
    scale_param: str | None = None

    def __init__(self, *, beam_waist_mm: float = 0.0) -> None:
        try:
            w = float(beam_waist_mm)
        except (TypeError, ValueError) as err:
            raise InputError(f"beam waist must be a number in mm, got {beam_waist_mm!r}",
                             name="beam_waist_mm") from err
        if not math.isfinite(w) or w < 0.0:
            raise InputError(f"beam waist must be >= 0 mm (1/e^2 radius), got {w}", name="beam_waist_mm")
        self.beam_waist_mm = w
        self.settings: dict[str, Any] = {"beam_waist_mm": w}
        self._conv_cache: OrderedDict[Any, Any] = OrderedDict()  # beam matrices, encircled tables (LRU)
        self._cache_lock = threading.Lock()

    def __repr__(self) -> str:
        s = ", ".join(f"{k}={v!r}" for k, v in self.settings.items())
        return f"{type(self).__name__}({s})"

    # -- what each model implements (pencil beam, no beam convolution) ------------------------------------
    @abc.abstractmethod
    def _profile0(self, r: np.ndarray, p: tuple[np.ndarray, ...]) -> np.ndarray:
        """Pencil-beam R(r); ``p`` holds each parameter with shape (..., 1), r has shape (m,)."""

    @abc.abstractmethod
    def _total0(self, p: tuple[np.ndarray, ...]) -> np.ndarray:
        """Plane integral of the pencil-beam profile; p entries of shape (...)."""

    @abc.abstractmethod
    def _transfer0(self, f: np.ndarray, p: tuple[np.ndarray, ...]) -> np.ndarray:
        """Normalized transfer of the pencil-beam profile; p entries broadcast against f."""

    @abc.abstractmethod
    def core_scale(self, theta: ArrayLike) -> float:
        """Length (mm) over which the profile changes near r = 0 (used to size quadratures)."""

    def _encircled0(self, rho: np.ndarray, p: tuple[np.ndarray, ...]) -> np.ndarray | None:
        """Closed-form fraction of the pencil-beam total within radius rho, or None (numerical)."""
        return None

    # -- input checking ----------------------------------------------------------------------------------
    def check_theta(self, theta: ArrayLike) -> np.ndarray:
        """Return ``theta`` as a float array of shape (..., k), raising InputError if it is unusable."""
        t = np.asarray(theta, dtype=float)
        k = len(self.param_names)
        if t.ndim == 0 or t.shape[-1] != k:
            raise InputError(f"{self.name} takes {k} parameters {self.param_names}, got shape {t.shape}",
                             name="theta")
        if not np.all(np.isfinite(t)):
            raise InputError("parameters must be finite", name="theta")
        if np.any(t <= 0.0):
            raise InputError(f"{self.name} parameters {self.param_names} must all be > 0", name="theta")
        return t

    def _split(self, t: np.ndarray, extra_dims: int = 1) -> tuple[np.ndarray, ...]:
        idx = (Ellipsis,) + (None,) * extra_dims
        return tuple(t[..., i][idx] for i in range(t.shape[-1]))

    @staticmethod
    def _check_r(r_mm: ArrayLike) -> np.ndarray:
        r = np.asarray(r_mm, dtype=float)
        if r.ndim != 1:
            raise InputError(f"radii must be a 1-D array (m,), got shape {r.shape}", name="r_mm")
        if not np.all(np.isfinite(r)) or np.any(r < 0):
            raise InputError("radii must be finite and >= 0 mm", name="r_mm")
        return r

    # -- public API --------------------------------------------------------------------------------------
    def profile(self, r_mm: ArrayLike, theta: ArrayLike) -> np.ndarray:
        """Absolute radial reflectance R(r) in 1/mm^2 per unit incident power.

        Parameters
        ----------
        r_mm : (m,) radii in mm, >= 0.
        theta : (k,) or (..., k) parameters in the units of ``param_names``.

        Returns
        -------
        (..., m) float64 array; its plane integral is :meth:`total`.
        """
        return self.profile_unchecked(self._check_r(r_mm), self.check_theta(theta))

    def profile_unchecked(self, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """:meth:`profile` without input checks, for hot loops on arrays already validated."""
        if self.beam_waist_mm == 0.0:
            return self._profile0(r, self._split(t))
        return self._beam_profile(r, t)

    def total(self, theta: ArrayLike) -> np.ndarray | float:
        """Total diffuse reflectance (plane integral of :meth:`profile`); float for one theta, else (...)."""
        t = self.check_theta(theta)
        out = np.asarray(self._total0(self._split(t, 0)), dtype=float)
        return float(out) if out.ndim == 0 else out

    def beam_transfer(self, f_per_mm: ArrayLike) -> np.ndarray:
        """Transfer of the normalized Gaussian beam: exp(-pi^2 w^2 f^2/2) (FT of exp(-2 r^2/w^2))."""
        f = np.asarray(f_per_mm, dtype=float)
        return np.exp(-0.5 * (np.pi * self.beam_waist_mm * f) ** 2)

    def transfer(self, f_per_mm: ArrayLike, theta: ArrayLike) -> np.ndarray:
        """2-D Fourier transform of the normalized PSF (radial, real), H(0) = 1.

        Parameters
        ----------
        f_per_mm : radial spatial frequency |f| in cycles/mm, any shape S.
        theta : (k,) or (..., k).

        Returns
        -------
        (..., *S) float64 array.
        """
        f = np.asarray(f_per_mm, dtype=float)
        if not np.all(np.isfinite(f)):
            raise InputError("frequencies must be finite (cycles/mm)", name="f_per_mm")
        t = self.check_theta(theta)
        f = np.abs(f)
        p = self._split(t, f.ndim)
        out = self._transfer0(f, p)
        if self.beam_waist_mm > 0.0:
            out = out * self.beam_transfer(f)
        return np.asarray(out, dtype=float)

    def encircled(self, rho_mm: ArrayLike, theta: ArrayLike) -> np.ndarray:
        """Fraction of the total reflectance within radius rho (0 at rho=0, 1 at infinity).

        Parameters
        ----------
        rho_mm : (m,) radii in mm.
        theta : (k,) or (..., k).

        Returns
        -------
        (..., m) float64 array in [0, 1].
        """
        rho = self._check_r(rho_mm)
        t = self.check_theta(theta)
        if self.beam_waist_mm == 0.0:
            closed = self._encircled0(rho, self._split(t))
            if closed is not None:
                return np.clip(closed, 0.0, 1.0)
        if self.beam_waist_mm > 0.0 and t.ndim == 1:
            return self._encircled_beam(rho, t)
        # numerical: 2 pi int_0^rho R(r) r dr with r = rho * exp(u), u in [ln 1e-8, 0]; R r^2 du is smooth
        x, w = _gauss_legendre(160)
        lo = math.log(1e-8)
        u = lo * (1.0 - x)
        safe = np.where(rho > 0, rho, 1.0)
        rr = safe[:, None] * np.exp(u)[None, :]  # (m, q)
        prof = self.profile(rr.ravel(), t).reshape(t.shape[:-1] + rr.shape)
        val = 2.0 * np.pi * np.sum(prof * rr**2 * (w * -lo), axis=-1)
        val = np.where(rho > 0, val, 0.0)
        tot = np.asarray(self._total0(self._split(t, 0)))[..., None]
        return np.clip(val / tot, 0.0, 1.0)

    def __getstate__(self) -> dict[str, Any]:  # picklable (multiprocessing): caches and lock stay behind
        state = dict(self.__dict__)
        state.pop("_cache_lock", None)
        state["_conv_cache"] = OrderedDict()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cache_lock = threading.Lock()

    def _cache_get(self, key: Any) -> Any:
        with self._cache_lock:
            return self._conv_cache.get(key)

    def _cache_put(self, key: Any, value: Any) -> None:
        with self._cache_lock:  # models are shared (sim caches them): keep the LRU consistent across threads
            self._conv_cache[key] = value
            while len(self._conv_cache) > 16:
                self._conv_cache.popitem(last=False)

    def _encircled_beam(self, rho: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Encircled fraction of the beam-convolved profile from one cumulative table (cached per theta).

        The beam profile is evaluated once on a log grid reaching past the pencil beam's 1 - 1e-9 radius
        plus 9 beam sigmas; 2 pi int R r^2 du (u = ln r) is integrated cumulatively (trapezoid) and
        interpolated in ln r.
        """
        key = ("enc", t.tobytes())
        tab = self._cache_get(key)
        if tab is None:
            s = self.beam_waist_mm / 2.0
            pencil = get_model(self.name, **{**self.settings, "beam_waist_mm": 0.0})
            r_far = pencil.radius_for_energy(t, 1.0 - 1e-9) + 9.0 * s
            grid = np.geomspace(1e-4 * min(s, pencil.core_scale(t)), r_far, 1500)
            prof = self._beam_profile(grid, t)
            f = 2.0 * np.pi * prof * grid**2
            du = np.diff(np.log(grid))
            cum = np.concatenate([[np.pi * prof[0] * grid[0] ** 2],  # disk below the first node, R ~ const
                                  np.cumsum(0.5 * (f[1:] + f[:-1]) * du)])
            cum[1:] += cum[0]
            tab = (np.log(grid), cum / float(self._total0(self._split(t, 0))))
            self._cache_put(key, tab)
        lg, c = tab
        out = np.interp(np.log(np.maximum(rho, 1e-300)), lg, c, left=0.0, right=1.0)
        return np.clip(np.where(rho > 0, out, 0.0), 0.0, 1.0)

    def radius_for_energy(self, theta: ArrayLike, energy: float = 0.999) -> float:
        """Radius (mm) holding the fraction ``energy`` of the total, for one parameter vector."""
        t = self.check_theta(theta)
        if t.ndim != 1:
            raise InputError("radius_for_energy takes one parameter vector (k,)", name="theta")
        energy = _check_energy(energy)
        hi = max(self.core_scale(t), self.beam_waist_mm, 1e-6)
        while float(self.encircled(np.array([hi]), t)[0]) < energy:
            hi *= 2.0
            if hi > 1e5:
                raise InputError(f"{self.name} at {t} does not reach energy {energy} within 1e5 mm",
                                 name="energy")
        return float(optimize.brentq(lambda x: float(self.encircled(np.array([x]), t)[0]) - energy,
                                     0.0, hi, xtol=1e-9 * hi, rtol=1e-10))

    def kernel(self, pixel_mm: float, theta: ArrayLike, *, energy: float = 0.999,
               max_side: int = 4097) -> np.ndarray:
        """2-D pixel kernel of the normalized PSF: odd side, centred, sum 1.

        Each entry is the PSF integrated over its pixel: the centre pixel by an exact radial integral
        (arc length of the circle inside the square), its neighbours by Gauss-Legendre cubature, far
        pixels by fewer nodes. The square is truncated at the radius holding ``energy`` of the total.

        Parameters
        ----------
        pixel_mm : pixel pitch in mm on the sample.
        theta : (k,) parameters.
        energy : fraction of the total the truncation radius holds, in (0, 1).
        max_side : largest allowed side in pixels; a larger kernel raises InputError.

        Returns
        -------
        (s, s) float64 array, s odd, sum 1.
        """
        p = _check_pixel(pixel_mm)
        t = self.check_theta(theta)
        if t.ndim != 1:
            raise InputError("kernel takes one parameter vector (k,)", name="theta")
        r_e = self.radius_for_energy(t, energy)
        half = int(math.ceil(r_e / p - 0.5))
        side = 2 * half + 1
        if side > max_side:
            raise InputError(f"kernel would be {side} px wide (> max_side={max_side}) at pixel {p} mm; use a "
                             f"coarser pixel_mm, a lower energy or a larger max_side", name="pixel_mm")
        # radial lookup table (log-log interpolation) for the off-centre pixels
        r_far = (half + 1.0) * p * math.sqrt(2.0)
        r_tab = np.geomspace(0.25 * p, r_far, 2048)
        lr_tab = np.log(r_tab)
        lR_tab = np.log(np.maximum(self.profile(r_tab, t), 1e-300))

        def prof_at(r: np.ndarray) -> np.ndarray:
            return np.exp(np.interp(np.log(np.maximum(r, 0.25 * p)), lr_tab, lR_tab))

        k = np.zeros((side, side))
        iy, ix = np.mgrid[-half:half + 1, -half:half + 1]
        cheb = np.maximum(np.abs(ix), np.abs(iy))
        for lo_d, hi_d, q in ((1, 1, 12), (2, 4, 6), (5, 16, 3), (17, 10**9, 1)):
            sel = (cheb >= lo_d) & (cheb <= hi_d)
            if not np.any(sel):
                continue
            x, w = _gauss_legendre(q)
            off = (x - 0.5) * p
            cx = ix[sel][:, None, None] * p + off[None, :, None]
            cy = iy[sel][:, None, None] * p + off[None, None, :]
            vals = prof_at(np.hypot(cx, cy).ravel()).reshape(cx.shape[0], q, q)
            k[sel] = np.einsum("nij,i,j->n", vals, w, w) * p * p
        k[half, half] = self._centre_pixel(p, t)
        if not np.all(np.isfinite(k)):
            raise InputError(f"{self.name} kernel is not finite at {t}", name="theta")
        return k / k.sum()

    def _centre_pixel(self, p: float, t: np.ndarray) -> float:
        """Integral of R over the centred square of side p: int R(r) L(r) dr, L the arc inside the square."""
        a = p / 2.0
        x, w = _gauss_legendre(48)
        # [0, a]: L = 2 pi r ; use r = a * x^2 to soften a 1/r or steep core
        r1 = a * x**2
        j1 = 2.0 * a * x
        v1 = np.sum(self.profile(r1, t) * 2.0 * np.pi * r1 * j1 * w)
        r2 = a + (math.sqrt(2.0) - 1.0) * a * x
        L2 = 2.0 * np.pi * r2 - 8.0 * r2 * np.arccos(np.clip(a / r2, -1.0, 1.0))
        v2 = np.sum(self.profile(r2, t) * L2 * w) * (math.sqrt(2.0) - 1.0) * a
        return float(v1 + v2)

    # -- Gaussian-beam convolution in profile space ----------------------------------------------------
    def _beam_profile(self, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """R_beam(r) = int_0^inf R(rho) (rho/s^2) exp(-(r-rho)^2/(2 s^2)) i0e(r rho/s^2) d rho, s = w/2.

        (2-D convolution of a radial function with a normalized Gaussian of per-axis variance s^2; the
        angular integral gives I0, written with i0e for stability.) R is evaluated on a shared log grid
        and interpolated linearly onto per-radius Gauss-Legendre nodes: the whole operation is one matrix.
        """
        s = self.beam_waist_mm / 2.0
        key = (r.tobytes(), s)
        mat_grid = self._cache_get(key)
        if mat_grid is None:
            mat_grid = self._beam_matrix(r, s)
            self._cache_put(key, mat_grid)
        mat, grid = mat_grid
        vals = self._profile0(grid, self._split(t))  # (..., g)
        return vals @ mat.T

    @staticmethod
    def _beam_matrix(r: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
        L = 9.0
        r_hi = float(r.max(initial=0.0)) + L * s
        g_lo = s * 1e-4  # below this the Gaussian weight (~rho/s^2) makes any integrable core negligible
        grid = np.geomspace(g_lo, r_hi * 1.01, 800)
        x, w = _gauss_legendre(64)
        a = np.maximum(0.0, r - L * s)[:, None]
        b = (r + L * s)[:, None]
        near = a == 0.0  # log substitution near the axis: rho = b exp(u), u in [ln(g_lo/b), 0]
        lo = np.log(g_lo / b)
        rho = np.where(near, b * np.exp(lo * (1.0 - x)), a + (b - a) * x)  # (m, q)
        wt = np.where(near, w * (-lo) * rho, w * (b - a))
        ri = r[:, None]
        ker = rho / s**2 * np.exp(-((ri - rho) ** 2) / (2 * s**2)) * special.i0e(ri * rho / s**2) * wt
        j = np.clip(np.searchsorted(grid, rho) - 1, 0, grid.size - 2)
        frac = (rho - grid[j]) / (grid[j + 1] - grid[j])
        rows = np.zeros((r.size, grid.size))
        ii = np.broadcast_to(np.arange(r.size)[:, None], j.shape)
        np.add.at(rows, (ii, j), ker * (1.0 - frac))
        np.add.at(rows, (ii, j + 1), ker * frac)
        return rows, grid


def _check_pixel(pixel_mm: float) -> float:
    try:
        p = float(pixel_mm)
    except (TypeError, ValueError) as err:
        raise InputError(f"pixel size must be a number in mm, got {pixel_mm!r}", name="pixel_mm") from err
    if not math.isfinite(p) or p <= 0.0:
        raise InputError(f"pixel size must be > 0 mm, got {p}", name="pixel_mm")
    return p


def _check_energy(energy: float) -> float:
    e = float(energy)
    if not (0.0 < e < 1.0):
        raise InputError(f"energy must be in (0, 1), e.g. 0.999; got {e}", name="energy")
    return e


# ---------------------------------------------------------------------------------------------------------
# Dipole and multipole
# ---------------------------------------------------------------------------------------------------------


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
        self.n = _check_index(n)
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


# ---------------------------------------------------------------------------------------------------------
# Empirical shape models
# ---------------------------------------------------------------------------------------------------------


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


def _kienle_patterson(**settings: Any) -> PSFModel:
    from labrig.analysis.psf_kp import KienlePattersonModel  # its own module (imports this one)

    return KienlePattersonModel(**settings)


def _mc(**settings: Any) -> PSFModel:
    from labrig.analysis.psf_mc import MCTransportModel  # its own module (imports this one)

    return MCTransportModel(**settings)


_MODELS: dict[str, Callable[..., PSFModel]] = {
    "dipole": DipoleModel,
    "multipole": MultipoleModel,
    "sog": SumOfGaussiansModel,
    "normalized_diffusion": NormalizedDiffusionModel,
    "exponential": ExponentialModel,
    "kienle_patterson": _kienle_patterson,  # fluence + flux diffusion (analysis/psf_kp.py)
    "mc": _mc,  # exact transport by scaling one Monte Carlo run per (g, n) (analysis/psf_mc.py)
}


def __getattr__(name: str) -> Any:  # the models of the split-off modules, importable from here too
    if name == "KienlePattersonModel":
        from labrig.analysis.psf_kp import KienlePattersonModel

        return KienlePattersonModel
    if name == "MCTransportModel":
        from labrig.analysis.psf_mc import MCTransportModel

        return MCTransportModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def model_names() -> tuple[str, ...]:
    """Names accepted by :func:`get_model`."""
    return tuple(_MODELS)


def get_model(name: str, **settings: Any) -> PSFModel:
    """Make a PSF model by name.

    Parameters
    ----------
    name : one of :func:`model_names` ("dipole", "multipole", "sog", "normalized_diffusion", "exponential",
        "kienle_patterson", "mc").
    **settings : the model's settings (``n``, ``beam_waist_mm``, ``thickness_mm``, ``channel``, ...).

    Returns
    -------
    PSFModel
    """
    try:
        cls = _MODELS[name]
    except KeyError:
        raise InputError(f"unknown PSF model {name!r}; choose one of {', '.join(_MODELS)}",
                         name="name") from None
    try:
        return cls(**settings)
    except TypeError as err:
        raise InputError(f"bad settings for model {name!r}: {err}", name="settings") from err


def transfer_grid(model: PSFModel, theta: ArrayLike, shape: tuple[int, int], pixel_mm: float, *,
                  rfft: bool = True) -> np.ndarray:
    """Transfer function H of the (continuous) PSF on the FFT frequency grid of an image.

    Parameters
    ----------
    model : the PSF model.
    theta : (k,) parameters.
    shape : (ny, nx) image shape in pixels.
    pixel_mm : pixel pitch on the sample in mm.
    rfft : True for the ``np.fft.rfft2`` layout (ny, nx//2 + 1), False for ``np.fft.fft2`` (ny, nx).

    Returns
    -------
    float64 array of H(|f|), H = 1 at the zero frequency.
    """
    p = _check_pixel(pixel_mm)
    try:
        ny, nx = (int(shape[0]), int(shape[1]))
    except (TypeError, ValueError, IndexError) as err:
        raise InputError(f"shape must be (ny, nx), got {shape!r}", name="shape") from err
    if ny < 1 or nx < 1 or len(shape) != 2:
        raise InputError(f"shape must be two positive sizes (ny, nx), got {shape!r}", name="shape")
    fy = np.fft.fftfreq(ny, d=p)
    fx = np.fft.rfftfreq(nx, d=p) if rfft else np.fft.fftfreq(nx, d=p)
    f = np.hypot(fy[:, None], fx[None, :])
    t = model.check_theta(theta)
    if t.ndim != 1:
        raise InputError("transfer_grid takes one parameter vector (k,)", name="theta")
    return np.asarray(model.transfer(f, t), dtype=np.float64)
