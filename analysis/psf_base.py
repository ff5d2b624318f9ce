"""The base of the radial PSF models: :class:`PSFModel` (profile, total, transfer, encircled energy, pixel
kernel, Gaussian-beam convolution) and the helpers every model shares.

Split from :mod:`labrig.analysis.psf_models` (which re-exports everything here); the conventions (units,
shapes, the beam) are described there.
"""

from __future__ import annotations

import abc
import math
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import optimize, special

from labrig.errors import InputError

__all__ = ["PSFModel"]

_GL_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1]."""
    if n not in _GL_CACHE:
        x, w = np.polynomial.legendre.leggauss(n)
        _GL_CACHE[n] = ((x + 1.0) / 2.0, w / 2.0)
    return _GL_CACHE[n]


def check_index(n: float) -> float:
    try:
        n = float(n)
    except (TypeError, ValueError) as err:
        raise InputError(f"refractive index must be a number, got {n!r}", name="n") from err
    if not math.isfinite(n) or n < 1.0 or n > 3.0:
        raise InputError(f"refractive index must be in [1, 3] (sample/ambient), got {n}; pass e.g. n=1.4",
                         name="n")
    return n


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
        x, w = gauss_legendre(160)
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
            from labrig.analysis.psf_models import get_model  # the registry (it imports this module)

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
        p = check_pixel(pixel_mm)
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
            x, w = gauss_legendre(q)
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
        x, w = gauss_legendre(48)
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
        x, w = gauss_legendre(64)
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


def check_pixel(pixel_mm: float) -> float:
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
