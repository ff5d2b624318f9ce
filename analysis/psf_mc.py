"""Exact transport at fitting speed: a PSF model from one Monte Carlo run per (g, n), by scaling.

For a homogeneous semi-infinite medium with a fixed phase function (Henyey-Greenstein ``g``) and a fixed
flat boundary (index ``n`` under air), the radiative transfer equation has only one length, 1/musp, and
one dimensionless parameter, rho = mua/musp. Measured in transport lengths (r* = r musp, L* = L musp) a
photon's path does not depend on musp, and absorption only multiplies its weight by exp(-rho L*)
(Graaff et al. 1993; Kienle & Patterson 1996; Alerstam, Andersson-Engels & Svensson 2008). So one run,
recording each escaping photon's exit radius r*, path length L*, exit angle and scattering count, gives
the pencil-beam reflectance of every (mua, musp) with rho >= the run's reference absorption rho_ref:

    R(r; mua, musp) = musp^2 R*(r musp; rho),   R*(r*; rho) = sum_p w_p exp(-(rho - rho_ref) L*_p) / (N area)

(docs/physics.md, "Exact transport by scaling"). It does not hold for slabs, layers, a glass cover or
another g: each of those is another run.

Tables
------
The runs are reduced to tables shipped as package data (``analysis/psf_tables/*.npz``, made by
``python -m labrig.sim._make_psf_tables``): per radial bin of r* (log-spaced, 360 bins from 1e-3 to 200
transport lengths) and per value of ln rho on a grid (81 points from the smallest reference to rho = 10),
the reflected weight D and its second moment V = sum of squared photon scores. The weight per bin is a
Laplace transform of the bin's path-length distribution, smooth and log-convex in rho, so ln D and
ln V are interpolated in rho by cubic splines on the geometric grid (error below 5 % of the bin's own MC
error, typically 1e-8 relative: tests/psf/test_psf_mc.py); r* scales
continuously with musp and the data's annuli are integrated on the scaled axis (uniform density within
one fine bin), never on fixed bin edges. Several reference absorptions are combined by the balance
heuristic of multiple importance sampling (Veach & Guibas 1995), so every rho has photons traced near it.

Two detections per table: ``"flux"``, the hemispherical exitance per area (what montecarlo.simulate's
R_r and the diffusion models' R(r) are), and ``"camera"``, what the rig's camera sees through a crossed
analyzer at near-normal view: the Lambertian-equivalent radiance along the normal (pi L(theta = 0)),
times the depolarized fraction of each photon (docs/physics.md, "The camera's view of the spot").

MC error
--------
:meth:`MCTransportModel.profile_and_variance` returns the model's own Monte Carlo variance with each
value (sum of squared photon scores per annulus); :func:`labrig.analysis.psf_fit.fit_psf` adds it to the
likelihood's variance. :meth:`MCTransportModel.profile_and_covariance` returns the exact covariance across
the data's bins instead: tridiagonal (neighbouring annuli share the fine bin at their common edge), whose
quadratic forms :func:`tridiagonal_forms` evaluates for many walkers at once (docs/physics.md section 15). :meth:`MCTransportModel.effective_sample_size` reports (sum w)^2 / sum w^2 per
radius: where rho L* is large, few photons carry the weight.

The fit's tables are smoothed in ln r* when loaded (:func:`smooth_table`: a local cubic per ln rho row,
bandwidth :data:`SMOOTH_BANDWIDTH`), so that the annuli's edges, which slide over the fine bins as musp scales
r*, do not read each bin's own noise into the model's derivatives; each smoothed bin's variance bounds the
smoothed table's correlated error from above (docs/physics.md section 15). The world's tables stay raw.

Beyond the radius where a table bin's effective sample size drops below 30 (a far tail, ~1e-6 of the
peak), the density continues as exp(-mu r*)/r*^2 with mu = sqrt(3 rho (1 + rho)) (the diffusion
asymptote), anchored on the last decade of well-sampled bins, with a stated 25 % relative error.

The tables (made, loaded, interpolated) are in :mod:`labrig.analysis.psf_mc_tables`; this module is the model.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy import interpolate, special

from labrig.analysis.psf_mc_tables import CAMERA_S_MAX as CAMERA_S_MAX
from labrig.analysis.psf_mc_tables import DEPOL_KP_TRANSPORT as DEPOL_KP_TRANSPORT
from labrig.analysis.psf_mc_tables import (
    DETECTIONS,
    SMOOTH_BANDWIDTH,
    TABLE_KINDS,
    MCTable,
    TableInterpolator,
    annulus_from_moments,
    available_tables,
    camera_weight,
    load_table,
    smooth_table,
    smoothing_risk,
    tabulate,
)
from labrig.analysis.psf_mc_tables import table_name as table_name
from labrig.analysis.psf_models import PSFModel, check_index
from labrig.errors import InputError

__all__ = ["MCTransportModel", "MCTable", "load_table", "available_tables", "tabulate", "TABLE_KINDS",
           "annulus_from_moments", "tridiagonal_forms", "smooth_table", "smoothing_risk", "SMOOTH_BANDWIDTH",
           "DETECTIONS", "camera_weight", "CAMERA_S_MAX", "DEPOL_KP_TRANSPORT"]


def tridiagonal_forms(d: np.ndarray, e: np.ndarray, y: np.ndarray, M: np.ndarray):
    """Quadratic forms of a symmetric positive definite tridiagonal covariance, for many at once.

    ``d`` (n, m) the diagonal, ``e`` (n, m - 1) the first off-diagonal, ``y`` (m,) or (n, m) and ``M`` (n, m):
    returns (y' S^-1 y, M' S^-1 y, M' S^-1 M, ln det S), each (n,), by the LDL' recursion (l_k = e_k / D_k,
    D_k+1 = d_k+1 - l_k e_k: Golub & Van Loan, Matrix Computations, 4th ed., section 4.3.6), O(m) per row.
    What a likelihood with the mc model's covariance (:meth:`MCTransportModel.profile_and_covariance`) needs:
    S = diag(sigma^2 + (s a M)^2) + a^2 (var on the diagonal, cov1 off it).
    """
    n, m = d.shape
    yb = np.broadcast_to(y, (n, m))
    Dk = np.empty((n, m))
    zy = np.empty((n, m))
    zm = np.empty((n, m))
    Dk[:, 0] = d[:, 0]
    zy[:, 0] = yb[:, 0]
    zm[:, 0] = M[:, 0]
    for k in range(1, m):  # forward: L z = v, with L unit lower bidiagonal (l_k = e_k / D_k)
        lk = e[:, k - 1] / Dk[:, k - 1]
        Dk[:, k] = d[:, k] - lk * e[:, k - 1]
        zy[:, k] = yb[:, k] - lk * zy[:, k - 1]
        zm[:, k] = M[:, k] - lk * zm[:, k - 1]
    iD = 1.0 / Dk
    return (np.einsum("nm,nm->n", zy * iD, zy), np.einsum("nm,nm->n", zm * iD, zy),
            np.einsum("nm,nm->n", zm * iD, zm), np.log(Dk).sum(axis=1))


# ---------------------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------------------


class MCTransportModel(PSFModel):
    """Pencil-beam reflectance of a semi-infinite medium by exact transport (Monte Carlo, scaled).

    Parameters ``(mua, musp)`` in 1/mm, as the dipole. Settings: ``g`` and ``n`` (a shipped table must
    exist: :func:`available_tables`), ``detection`` ("camera": what the rig's camera sees through the
    crossed analyzer; "flux": hemispherical exitance, the quantity of montecarlo.simulate and the
    diffusion models), ``table`` ("fit", or "world": the independent runs the simulated rig renders
    with), ``beam_waist_mm``, ``smooth`` (the table's smoothing bandwidth in ln r*, 0 for the raw table; default:
    the fit's tables smoothed by :data:`SMOOTH_BANDWIDTH`, the world's raw: :func:`smooth_table`).

    Support: mua/musp within the table's [rho_min, rho_max] (1e-3 to 10); outside it the profile is NaN, so
    fits see zero likelihood there (the prior's lower bound on mua is rho_min * musp).
    """

    name = "mc"
    param_names = ("mua", "musp")
    bounds = ((1e-4, 10.0), (0.05, 100.0))

    def __init__(self, *, g: float = 0.8, n: float = 1.4, detection: str = "camera", table: str = "fit",
                 beam_waist_mm: float = 0.0, smooth: float | None = None) -> None:
        super().__init__(beam_waist_mm=beam_waist_mm)
        self.n = check_index(n)
        try:
            self.g = float(g)
        except (TypeError, ValueError) as err:
            raise InputError(f"g must be a number in (-1, 1), got {g!r}", name="g") from err
        if detection not in DETECTIONS:
            raise InputError(f"detection must be one of {DETECTIONS}, got {detection!r}", name="detection")
        self.detection = detection
        self.table_kind = table
        self.table = load_table(self.g, self.n, table, smooth, detection)
        self._ip = TableInterpolator(self.table, detection)
        self.rho_min, self.rho_max = self.table.rho_min, self.table.rho_max
        self.smooth = float(self.table.meta.get("smooth_bandwidth", 0.0))
        self.settings.update(g=self.g, n=self.n, detection=detection, table=table, smooth=self.smooth)

    @classmethod
    def from_table(cls, table: MCTable, *, detection: str = "camera", beam_waist_mm: float = 0.0) -> MCTransportModel:
        """The model on a given table of a shipped (g, n) (a bench's own runs, a smoothed copy): the shipped raw
        table's model with ``table`` in its place."""
        if not isinstance(table, MCTable):
            raise InputError(f"table must be an MCTable (tabulate or load_table), got {type(table).__name__}",
                             name="table")
        m = cls(g=table.g, n=table.n, detection=detection, table=table.kind, beam_waist_mm=beam_waist_mm,
                smooth=0.0)
        m.table = table
        m._ip = TableInterpolator(table, detection)
        m.rho_min, m.rho_max = table.rho_min, table.rho_max
        m.smooth = float(table.meta.get("smooth_bandwidth", 0.0))
        m.settings.update(smooth=m.smooth)
        return m

    # -- core evaluation -------------------------------------------------------------------------------
    def _rho(self, mua: np.ndarray, musp: np.ndarray) -> np.ndarray:
        rho = np.asarray(mua / musp, dtype=float)
        # a small tolerance at the grid's ends (round-off of exp(ln rho)); beyond it: outside the support
        lo, hi = self.rho_min * (1 - 1e-9), self.rho_max * (1 + 1e-9)
        rmin, rmax = float(rho.min(initial=np.inf)), float(rho.max(initial=-np.inf))
        if rmin >= self.rho_min and rmax <= self.rho_max:
            return rho
        return np.where((rho >= lo) & (rho <= hi), np.clip(rho, self.rho_min, self.rho_max), np.nan)

    def _tables(self, t: np.ndarray):
        """Per theta row (n, 2): D, V (n, J), core (n,), musp (n,), inside (n,) bool."""
        t2 = t.reshape(-1, 2)
        rho = self._rho(t2[:, 0], t2[:, 1])
        inside = np.isfinite(rho)
        D, V, core = self._ip.at(np.where(inside, rho, self.rho_min))
        return D, V, core, t2[:, 1], inside

    def _point(self, r: np.ndarray, t: np.ndarray, want_var: bool = False):
        """Pencil-beam density (and its MC variance) at radii r (m,) for thetas t (..., 2): (..., m).

        Log-linear interpolation in ln r* between the geometric centres of the fine bins; only the bins
        the radii fall in are evaluated."""
        ip = self._ip
        t2 = t.reshape(-1, 2)
        musp = t2[:, 1]
        rho = self._rho(t2[:, 0], musp)
        inside = np.isfinite(rho)
        rs = r[None, :] * musp[:, None]  # (n, m) transport lengths
        x = (np.log(np.maximum(rs, 1e-300)) - ip.lc0) * (1.0 / ip.dl)
        np.clip(x, 0.0, ip.J - 1.0, out=x)
        i0 = np.minimum(x.astype(np.intp), ip.J - 2)
        fr = x - i0
        lo = int(i0.min())
        hi = int(i0.max()) + 2
        dv = ip.cols(np.where(inside, rho, self.rho_min), lo, hi)  # (n, k, 2)
        dens = np.log(dv[..., 0] * ip.inv_area[lo:hi])
        n, k = dens.shape
        flat = (i0 - lo) + (np.arange(n) * k)[:, None]
        df = dens.ravel()
        a, b = df[flat], df[flat + 1]
        scale = (musp * musp)[:, None]
        val = np.exp(a + (b - a) * fr) * scale
        val[rs > ip.edges[-1]] = 0.0
        val[~inside] = np.nan
        shape = t.shape[:-1] + (r.size,)
        if not want_var:
            return val.reshape(shape)
        vf = (dv[..., 1] * ip.inv_area[lo:hi] ** 2).ravel()
        var = ((1 - fr) ** 2 * vf[flat] + fr * fr * vf[flat + 1]) * scale * scale
        return val.reshape(shape), var.reshape(shape)

    def _cumulative(self, D: np.ndarray, core: np.ndarray, x: np.ndarray, V: np.ndarray | None = None,
                    first: int = 0, log_x: np.ndarray | None = None):
        """Encircled weight within r* = x (n, m), per launched photon (and the variance share: sum of the
        bins' V times the fraction of each bin inside, for annulus differences). ``D`` may hold only the
        bins ``first``.. (then the weight below them is left out: differences are unchanged)."""
        ip = self._ip
        n, J = D.shape
        W = D if V is None else np.concatenate([D, V], axis=1)  # (n, J) or (n, 2J): one cumsum for both
        C = np.cumsum(W.reshape(n, -1, J), axis=2).reshape(n, -1)  # D and V each from their first bin
        C -= W  # weight below each bin's inner edge (the core added below)
        if log_x is None:
            xe = np.clip(x, ip.edges[0], ip.edges[-1] * (1 - 1e-12))
            log_x = np.log(xe)
        else:  # the caller knows x is inside the table's bins
            xe = x
        jg = ((log_x - ip.le0) * (1.0 / ip.dl)).astype(np.intp)
        np.clip(jg, first, first + J - 1, out=jg)
        frac = np.clip((xe * xe - ip.e2[jg]) * ip.inv_de2[jg], 0.0, 1.0)
        flat = (jg - first) + (np.arange(n) * W.shape[1])[:, None]
        Cf, Wf = C.ravel(), W.ravel()
        out = Cf[flat] + frac * Wf[flat] + core[:, None]
        inner = x < ip.edges[0]
        any_inner = bool(inner.any())
        if any_inner:
            out = np.where(inner, core[:, None] * (x / ip.edges[0]) ** 2, out)
        if V is None:
            return out, None
        outv = Cf[flat + J] + frac * Wf[flat + J]
        return out, (np.where(inner, 0.0, outv) if any_inner else outv)

    def annulus_mean(self, r_in_mm: ArrayLike, r_out_mm: ArrayLike, theta: ArrayLike, *,
                     want_var: bool = False):
        """Mean pencil-beam R over annuli [r_in, r_out] (mm), 1/mm^2, from the scaled table (exact for a
        density uniform within each fine bin); with ``want_var`` also its Monte Carlo variance.

        Returns (..., m) arrays (NaN where mua/musp is outside the table).
        """
        a = self._check_r(r_in_mm)
        b = self._check_r(r_out_mm)
        if a.shape != b.shape or np.any(b <= a):
            raise InputError("annuli need r_out > r_in, of one shape", name="r_out_mm")
        t = self.check_theta(theta)
        return self._annulus(a, b, t, want_var)

    def _annulus(self, a: np.ndarray, b: np.ndarray, t: np.ndarray, want_var: bool, want_cols: bool = False):
        """Annulus means (and their conservative MC variances); ``want_cols`` also returns the fine bins'
        V (n, k) from bin ``lo`` on and lo, as (val, var, V, lo) on flat rows (profile_and_covariance)."""
        ip = self._ip
        t2 = t.reshape(-1, 2)
        musp = t2[:, 1]
        rho = self._rho(t2[:, 0], musp)
        inside = np.isfinite(rho)
        rr = rho if inside.all() else np.where(inside, rho, self.rho_min)
        m = a.size
        key = ("ab", a.tobytes(), b.tobytes())
        geo = self._cache_get(key)
        if geo is None:  # what depends on the annuli only
            ab = np.concatenate([a, b])
            geo = (ab, np.log(np.maximum(ab, 1e-300)), 1.0 / (np.pi * (b * b - a * a)))
            self._cache_put(key, geo)
        ab, lab, inv_area = geo
        x = ab[None, :] * musp[:, None]  # (n, 2m) transport lengths
        if float(x.min()) < ip.edges[0]:  # reaches into the core: the whole table
            D, V, core = ip.at(rr)
            c2, v2 = self._cumulative(D, core, x, V if want_var else None)
            cols_v, lo = V, 0
        else:  # only the bins the annuli cover: an offset common to both edges cancels
            lx = lab[None, :] + np.log(musp)[:, None]
            j = ((lx - ip.le0) * (1.0 / ip.dl)).astype(np.intp)
            lo, hi = max(int(j.min()), 0), min(int(j.max()) + 1, ip.J)
            dv = ip.cols(rr, lo, hi)
            c2, v2 = self._cumulative(dv[..., 0], np.zeros(len(rr)), x, dv[..., 1] if want_var else None,
                                      first=lo, log_x=lx)
            cols_v = dv[..., 1]
        val = (c2[:, m:] - c2[:, :m]) * inv_area
        if not inside.all():
            val[~inside] = np.nan
        shape = t.shape[:-1] + (m,)
        if not want_var:
            return val.reshape(shape)
        assert v2 is not None
        var = np.maximum(v2[:, m:] - v2[:, :m], 0.0) * (inv_area * inv_area)
        if want_cols:
            return val, var, cols_v, lo
        return val.reshape(shape), var.reshape(shape)

    # -- the fit's hook: profile and its MC variance ---------------------------------------------------
    def profile_and_variance(self, r: np.ndarray, rsd: np.ndarray | None, t: np.ndarray):
        """Model values and their Monte Carlo variances for fit bins at r (m,) with radius spread rsd.

        With ``rsd`` each bin is the annulus [a, b] whose uniform area density has mean radius r and
        spread rsd (:func:`annulus_from_moments`), integrated on the scaled axis; without, the point value. With a beam, the beam
        convolution of the point profile and the pencil beam's variance (conservative: the beam averages).
        """
        if self.beam_waist_mm > 0.0:
            val = self._beam_profile(r, t)
            _, var = self._point(r, t, want_var=True)
            return val, var
        if rsd is None:
            return self._point(r, t, want_var=True)
        key = ("annuli", r.tobytes(), rsd.tobytes())
        ab = self._cache_get(key)
        if ab is None:
            ab = annulus_from_moments(r, rsd)
            self._cache_put(key, ab)
        return self._annulus(ab[0], ab[1], t, True)

    def profile_and_covariance(self, r: np.ndarray, rsd: np.ndarray | None, t: np.ndarray):
        """Model values and the exact Monte Carlo covariance of fit bins at r (m,) with spread rsd, per theta.

        A bin's value is sum_j F_kj D_j over the fine table bins j (F: the fraction of bin j's area inside the
        annulus, over the annulus's area), and the D_j are independent (each photon exits once, in one bin), so
        Cov(k, l) = sum_j F_kj F_lj V_j: the diagonal sum_j F_kj^2 V_j (``profile_and_variance`` returns the
        larger, conservative sum_j F_kj V_j) and, where two annuli share a fine bin at their common edge, one
        off-diagonal. Annuli at least one fine bin wide share nothing further, so the covariance is tridiagonal.

        Inside an annulus every fine bin has F = 1 / area, so the exact diagonal is the conservative one (the
        cumulative sums of ``profile_and_variance``) less f (1 - f) V / area^2 at the two partly covered edge
        bins (f their covered fraction), and the off-diagonal is the sum over the few bins both annuli cover:
        O(m) per theta, as fast as the values (:meth:`_covariance_full` is the direct sum, for the tests).

        Returns
        -------
        value : (..., m); var : (..., m) the diagonal; cov1 : (..., m - 1) Cov(k, k + 1).
        Without ``rsd`` or with a beam: the point variance of ``profile_and_variance`` and cov1 = 0.
        """
        if self.beam_waist_mm > 0.0 or rsd is None:
            val, var = self.profile_and_variance(r, rsd, t)
            return val, var, np.zeros(val.shape[:-1] + (max(r.size - 1, 0),))
        key = ("annuli", r.tobytes(), rsd.tobytes())
        ab = self._cache_get(key)
        if ab is None:
            ab = annulus_from_moments(r, rsd)
            self._cache_put(key, ab)
        a, b = ab
        val, var_cons, V, lo = self._annulus(a, b, t, True, want_cols=True)  # V: the fine bins' from lo on
        lead = t.shape[:-1]
        m = r.size
        ip = self._ip
        t2 = t.reshape(-1, 2)
        musp = t2[:, 1]
        rho = self._rho(t2[:, 0], musp)
        inside = np.isfinite(rho)
        x = np.concatenate([a, b])[None, :] * musp[:, None]  # (n, 2m) edges in transport lengths
        # an edge inside the table's core (below its first bin) or beyond its last covers no fine bin in part
        xe = np.clip(x, ip.edges[0], ip.edges[-1] * (1 - 1e-12))
        j = np.clip(ip.bin_of(xe), lo, lo + V.shape[1] - 1)
        p = np.clip((xe * xe - ip.e2[j]) * ip.inv_de2[j], 0.0, 1.0)  # the area fraction of bin j below the edge
        hi = lo + V.shape[1]
        ja, jb, pa, pb = j[:, :m], j[:, m:], p[:, :m], p[:, m:]
        Va = np.take_along_axis(V, ja - lo, axis=1)
        Vb = np.take_along_axis(V, jb - lo, axis=1)
        same = ja == jb
        f = pb - pa
        inv_area = 1.0 / (np.pi * (b * b - a * a))
        corr = np.where(same, f * (1.0 - f) * Va, pa * (1.0 - pa) * Va + pb * (1.0 - pb) * Vb)
        var = np.maximum(var_cons - corr * (inv_area * inv_area)[None, :], 0.0)

        def frac(jj: np.ndarray, k: slice) -> np.ndarray:  # the fraction of fine bin jj the annuli k cover
            a_, b_, pa_, pb_ = ja[:, k], jb[:, k], pa[:, k], pb[:, k]
            return np.where((jj < a_) | (jj > b_), 0.0,
                            np.where(a_ == b_, pb_ - pa_,
                                     np.where(jj == a_, 1.0 - pa_, np.where(jj == b_, pb_, 1.0))))

        k0, k1 = slice(0, m - 1), slice(1, m)
        j0 = np.maximum(ja[:, k0], ja[:, k1])
        j1 = np.minimum(jb[:, k0], jb[:, k1])
        width = int(np.max(j1 - j0, initial=-1)) + 1  # the most fine bins two neighbours share (1 or 2)
        cov1 = np.zeros((val.shape[0], max(m - 1, 0)))
        for w in range(max(width, 0)):
            jj = j0 + w
            Vj = np.take_along_axis(V, np.minimum(jj, hi - 1) - lo, axis=1)
            cov1 += frac(jj, k0) * frac(jj, k1) * Vj
        cov1 *= (inv_area[:-1] * inv_area[1:])[None, :]
        var[~inside] = np.nan
        cov1[~inside] = np.nan
        return val.reshape(lead + (m,)), var.reshape(lead + (m,)), cov1.reshape(lead + (m - 1,))

    def _covariance_full(self, r: np.ndarray, rsd: np.ndarray, t: np.ndarray):
        """(value, var, cov1) of :meth:`profile_and_covariance` by the direct sums over every fine bin
        (F (n, m, k) explicitly: 20x slower; the reference its test compares with)."""
        a, b = annulus_from_moments(r, rsd)
        F, lo, val = self._fractions(a, b, t)
        ip = self._ip
        t2 = t.reshape(-1, 2)
        rho = self._rho(t2[:, 0], t2[:, 1])
        inside = np.isfinite(rho)
        dv = ip.cols(np.where(inside, rho, self.rho_min), lo, lo + F.shape[-1])
        V = dv[..., 1]  # (n, k)
        FV = F * V[:, None, :]
        var = np.einsum("nmk,nmk->nm", FV, F)
        cov1 = np.einsum("nmk,nmk->nm", FV[:, :-1], F[:, 1:])
        var[~inside] = np.nan
        cov1[~inside] = np.nan
        return val, var, cov1

    def model_covariance(self, r: np.ndarray, rsd: np.ndarray | None, theta: ArrayLike) -> np.ndarray:
        """The full (..., m, m) Monte Carlo covariance of the model's bin values (tridiagonal: see
        :meth:`profile_and_covariance`), in the model's units (1/mm^2 per unit amplitude)."""
        t = self.check_theta(theta)
        _, var, cov1 = self.profile_and_covariance(np.asarray(r, float), None if rsd is None else
                                                   np.asarray(rsd, float), t)
        m = var.shape[-1]
        C = np.zeros(var.shape[:-1] + (m, m))
        i = np.arange(m)
        C[..., i, i] = var
        C[..., i[:-1], i[1:]] = cov1
        C[..., i[1:], i[:-1]] = cov1
        return C

    def _fractions(self, a: np.ndarray, b: np.ndarray, t: np.ndarray):
        """F (n, m, k): the fraction of fine bins lo..lo+k-1 inside each annulus [a, b] (mm) over the annulus's
        area (mm^2), per theta row; also lo and the values F @ D (n, m)."""
        ip = self._ip
        t2 = t.reshape(-1, 2)
        musp = t2[:, 1]
        rho = self._rho(t2[:, 0], musp)
        inside = np.isfinite(rho)
        xa, xb = a[None, :] * musp[:, None], b[None, :] * musp[:, None]  # (n, m) transport lengths
        lo = max(int(ip.bin_of(xa).min()) - 1, 0)
        hi = min(int(ip.bin_of(xb).max()) + 2, ip.J)
        e = ip.edges[lo:hi + 1]
        e2 = e * e
        lo2 = np.maximum(xa[..., None], e[None, None, :-1]) ** 2
        hi2 = np.minimum(xb[..., None], e[None, None, 1:]) ** 2
        frac = np.clip(hi2 - lo2, 0.0, None) / (e2[1:] - e2[:-1])
        F = frac / (np.pi * (b * b - a * a))[None, :, None]
        dv = ip.cols(np.where(inside, rho, self.rho_min), lo, hi)
        val = np.einsum("nmk,nk->nm", F, dv[..., 0])
        val[~inside] = np.nan
        return F, lo, val

    def effective_sample_size(self, r_mm: ArrayLike, theta: ArrayLike) -> np.ndarray:
        """(sum w)^2 / sum w^2 of the photons scoring the table bin at each radius (mm): the number of
        equally weighted photons the estimate is worth (small where mua L* is large)."""
        r = self._check_r(r_mm)
        t = self.check_theta(theta)
        D, V, _, musp, _ = self._tables(t)
        ip = self._ip
        x = np.log(np.maximum(r[None, :] * musp[:, None], 1e-300)) / 1.0
        j = np.clip(((x - math.log(ip.edges[0])) / ip.dl).astype(np.intp), 0, ip.J - 1)
        ess = np.take_along_axis(D * D / np.maximum(V, 1e-300), j, axis=1)
        return ess.reshape(t.shape[:-1] + (r.size,))

    # -- PSFModel interface ----------------------------------------------------------------------------
    def _profile0(self, r, p):
        mua, musp = p
        t = np.stack(np.broadcast_arrays(mua[..., 0], musp[..., 0]), axis=-1)
        return self._point(r, t)

    def _total0(self, p):
        mua, musp = p
        t = np.stack(np.broadcast_arrays(np.asarray(mua, float), np.asarray(musp, float)), axis=-1)
        D, _, core, _, inside = self._tables(t)
        tot = np.where(inside, D.sum(axis=1) + core, np.nan)
        return tot.reshape(t.shape[:-1])

    def _encircled0(self, rho, p):
        mua, musp = p
        t = np.stack(np.broadcast_arrays(mua[..., 0], musp[..., 0]), axis=-1)
        D, _, core, mus, inside = self._tables(t)
        c, _ = self._cumulative(D, core, rho[None, :] * mus[:, None])
        tot = (D.sum(axis=1) + core)[:, None]
        out = np.where(inside[:, None], c / tot, np.nan)
        return out.reshape(t.shape[:-1] + (rho.size,))

    def _transfer0(self, f, p):
        """Hankel transform of the tabulated density, bin by bin: the area mean of J0(k r) over [a, b] is
        2 [b J1(k b) - a J1(k a)] / (k (b^2 - a^2)) (from d/dx [x J1(x)] = x J0(x))."""
        mua, musp = p
        shape_t = np.broadcast_shapes(np.shape(mua), np.shape(musp))
        t = np.stack([np.broadcast_to(mua, shape_t), np.broadcast_to(musp, shape_t)], axis=-1)
        lead = t.shape[:t.ndim - 1 - f.ndim] if f.ndim else t.shape[:-1]
        t2 = t.reshape(-1, 2)
        D, _, core, mus, inside = self._tables(t2)
        tot = D.sum(axis=1) + core
        e = self._ip.edges
        fl = f.ravel()
        if fl.size > 1024:  # image grids: exact on 1024 geometric frequencies, cubic in ln f between
            pos = fl[fl > 0]
            if pos.size:
                fu = np.concatenate([[0.0], np.geomspace(pos.min(), pos.max(), 1023)])
                tab = self._transfer0(fu, (t2[:, 0:1], t2[:, 1:2]))
                lf = np.log(np.maximum(fl, pos.min()))
                lu = np.log(fu[1:])
                out = np.stack([np.where(fl > 0, interpolate.CubicSpline(lu, row[1:])(lf), 1.0) for row in tab])
                return out.reshape(lead + f.shape)
        out = np.empty((t2.shape[0], fl.size))
        step = max(1, 2_000_000 // (e.size + 1))
        for i in range(t2.shape[0]):
            w = np.concatenate([[core[i]], D[i]]) / tot[i]
            for lo in range(0, fl.size, step):
                k = 2.0 * np.pi * fl[lo:lo + step, None] / mus[i]  # per transport length
                ke = k * e[None, :]
                with np.errstate(invalid="ignore", divide="ignore"):
                    xj = np.where(ke > 0, e[None, :] * special.j1(ke) / np.where(k > 0, k, 1.0), 0.5 * e * e)
                    disk0 = np.where(ke[:, :1] > 0, 2.0 * special.j1(ke[:, :1]) / np.where(ke[:, :1] > 0,
                                                                                            ke[:, :1], 1.0), 1.0)
                    ann = 2.0 * (xj[:, 1:] - xj[:, :-1]) / (e[1:] ** 2 - e[:-1] ** 2)
                    ann = np.where(k > 0, ann, 1.0)
                out[i, lo:lo + step] = disk0[:, 0] * w[0] + ann @ w[1:]
            if not inside[i]:
                out[i] = np.nan
        return out.reshape(lead + f.shape)

    def core_scale(self, theta):
        t = self.check_theta(theta)
        return float(1.0 / (t[..., 0] + t[..., 1]).max())

    def sigma_tr(self, theta: ArrayLike) -> np.ndarray | float:
        """Diffusion's effective attenuation sqrt(3 mua (mua+musp)) in 1/mm (for comparison)."""
        t = self.check_theta(theta)
        out = np.sqrt(3.0 * t[..., 0] * (t[..., 0] + t[..., 1]))
        return float(out) if out.ndim == 0 else out
