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
likelihood's variance. :meth:`MCTransportModel.effective_sample_size` reports (sum w)^2 / sum w^2 per
radius: where rho L* is large, few photons carry the weight.

Beyond the radius where a table bin's effective sample size drops below 30 (a far tail, ~1e-6 of the
peak), the density continues as exp(-mu r*)/r*^2 with mu = sqrt(3 rho (1 + rho)) (the diffusion
asymptote), anchored on the last decade of well-sampled bins, with a stated 25 % relative error.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import interpolate, special

from labrig.analysis.psf_models import PSFModel, _check_index
from labrig.errors import InputError

__all__ = ["MCTransportModel", "MCTable", "load_table", "available_tables", "tabulate", "TABLE_KINDS",
           "annulus_from_moments",
           "DETECTIONS", "camera_weight", "CAMERA_S_MAX", "DEPOL_KP_TRANSPORT"]

TABLE_KINDS = ("fit", "world")  # two independent sets of runs: the fit model and the simulated world
DETECTIONS = ("camera", "flux")
#: sin^2 of the largest exit angle the camera estimator uses (45 degrees), docs/physics.md
CAMERA_S_MAX = 0.5
#: scatterings per transport length over which linear polarization is lost, in units of 1/(1 - g)
DEPOL_KP_TRANSPORT = 1.0
_ESS_TAIL = 30.0  # table bins with fewer effective photons continue as the diffusion asymptote
_TAIL_REL_ERR = 0.25


def camera_weight(sin2_out: np.ndarray, scatterings: np.ndarray, g: float, *, s_max: float = CAMERA_S_MAX,
                  kp_transport: float = DEPOL_KP_TRANSPORT) -> np.ndarray:
    """Per-photon factor turning an exiting photon's weight into its share of the camera's signal.

    Radiance along the normal: flux per unit sin^2(theta_out) is pi L, so pi L(0) is the density of the
    exiting weight in s = sin^2(theta_out) at s = 0, estimated without bias for a density linear in s by
    the boundary kernel K(s) = (4 - 6 s/S)/S on [0, S] (local-linear boundary kernel, e.g. Jones 1993,
    Stat. Comput. 3:135; here S = ``s_max``). Depolarization: the crossed analyzer passes (1 - P)/2 of a
    photon with degree of linear polarization P, P = exp(-k (1 - g)/kp) after k scatterings (exponential
    loss of linear polarization over about one transport length: MacKintosh et al. 1989, Phys. Rev. B
    40:9342; Xu & Alfano 2005, Phys. Rev. Lett. 95:213901; the value kp = 1 is this project's assumption).
    The factor 1/2 of fully depolarized light stays with the renderer (half passes the analyzer), so the
    weight here tends to K(s) for many scatterings.
    """
    s = np.asarray(sin2_out, dtype=float)
    k = np.asarray(scatterings, dtype=float)
    kern = np.where(s < s_max, (4.0 - 6.0 * s / s_max) / s_max, 0.0)
    return kern * (1.0 - np.exp(-k * (1.0 - g) / kp_transport))


# ---------------------------------------------------------------------------------------------------------
# tables
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MCTable:
    """A scaling table of one (g, n): per ln rho grid point and radial bin of r*, ln D and ln V.

    Attributes
    ----------
    g, n : the medium. kind : "fit" or "world" (independent runs). seeds : master seeds of the runs.
    rho_refs, photons : reference absorptions mua/musp and photons launched at each.
    edges : (J + 1,) bin edges of r* (transport lengths), geometric; the core r* < edges[0] is ``core``.
    u : (I,) ln rho grid. lnD, lnV : {detection: (I, J)}; core : {detection: (I,)} weight inside edges[0].
    tail : {detection: (I, J) bool}, bins continued by the diffusion asymptote.
    """

    g: float
    n: float
    kind: str
    seeds: tuple[int, ...]
    rho_refs: np.ndarray
    photons: np.ndarray
    edges: np.ndarray
    u: np.ndarray
    lnD: dict[str, np.ndarray]
    lnV: dict[str, np.ndarray]
    core: dict[str, np.ndarray]
    tail: dict[str, np.ndarray]
    meta: dict[str, Any]

    @property
    def rho_min(self) -> float:
        return float(math.exp(self.u[0]))

    @property
    def rho_max(self) -> float:
        return float(math.exp(self.u[-1]))

    def save(self, path: Any) -> None:
        arrs: dict[str, Any] = {"g": self.g, "n": self.n, "kind": self.kind, "seeds": np.array(self.seeds),
                                "rho_refs": self.rho_refs, "photons": self.photons, "edges": self.edges,
                                "u": self.u}
        for d in self.lnD:
            arrs[f"lnD_{d}"] = self.lnD[d].astype(np.float32)
            arrs[f"lnV_{d}"] = self.lnV[d].astype(np.float32)
            arrs[f"core_{d}"] = self.core[d]
            arrs[f"tail_{d}"] = np.packbits(self.tail[d])
        for k, v in self.meta.items():
            arrs[f"meta_{k}"] = v
        np.savez_compressed(path, **arrs)

    @classmethod
    def load(cls, source: Any) -> MCTable:
        with np.load(source, allow_pickle=False) as z:
            dets = [k[4:] for k in z.files if k.startswith("lnD_")]
            shape = z[f"lnD_{dets[0]}"].shape
            return cls(g=float(z["g"]), n=float(z["n"]), kind=str(z["kind"]),
                       seeds=tuple(int(s) for s in z["seeds"]), rho_refs=z["rho_refs"], photons=z["photons"],
                       edges=z["edges"], u=z["u"],
                       lnD={d: z[f"lnD_{d}"].astype(float) for d in dets},
                       lnV={d: z[f"lnV_{d}"].astype(float) for d in dets},
                       core={d: z[f"core_{d}"] for d in dets},
                       tail={d: np.unpackbits(z[f"tail_{d}"], count=shape[0] * shape[1]).reshape(shape)
                             .astype(bool) for d in dets},
                       meta={k[5:]: z[k].item() if z[k].ndim == 0 else z[k] for k in z.files
                             if k.startswith("meta_")})


def table_name(g: float, n: float, kind: str) -> str:
    return f"mc_g{g:.2f}_n{n:.3f}_{kind}.npz"


_TABLES: dict[tuple[float, float, str], MCTable] = {}
_TABLES_LOCK = threading.Lock()


def available_tables(kind: str = "fit") -> list[tuple[float, float]]:
    """(g, n) pairs with a shipped table of ``kind``."""
    out = []
    for f in resources.files("labrig.analysis").joinpath("psf_tables").iterdir():
        nm = f.name
        if nm.startswith("mc_g") and nm.endswith(f"_{kind}.npz"):
            g_s, n_s = nm[4:].split("_")[:2]
            out.append((float(g_s), float(n_s[1:])))
    return sorted(out)


def load_table(g: float, n: float, kind: str = "fit") -> MCTable:
    """The shipped table of (g, n) and ``kind`` ("fit" or "world"), cached; InputError naming the available
    ones when there is none."""
    if kind not in TABLE_KINDS:
        raise InputError(f"table kind must be one of {TABLE_KINDS}, got {kind!r}", name="table")
    key = (round(float(g), 2), round(float(n), 3), kind)
    with _TABLES_LOCK:
        if key in _TABLES:
            return _TABLES[key]
    res = resources.files("labrig.analysis").joinpath("psf_tables", table_name(key[0], key[1], kind))
    if not res.is_file():
        have = ", ".join(f"(g={a:g}, n={b:g})" for a, b in available_tables(kind)) or "none"
        raise InputError(f"no Monte Carlo table for g={g:g}, n={n:g} ({kind}); shipped: {have}. Make one with "
                         "python -m labrig.sim._make_psf_tables --g G --n N", name="g")
    with res.open("rb") as fh:
        tab = MCTable.load(fh)
    with _TABLES_LOCK:
        _TABLES[key] = tab
    return tab


def tabulate(runs: list[dict[str, Any]], g: float, n: float, *, kind: str = "fit", seeds: tuple[int, ...] = (),
             r_lo: float = 1e-3, r_hi: float = 200.0, n_bins: int = 360, rho_hi: float = 10.0,
             n_rho: int = 81, s_max: float = CAMERA_S_MAX, kp_transport: float = DEPOL_KP_TRANSPORT,
             chunk: int = 1_000_000) -> MCTable:
    """Reduce scaling runs to an :class:`MCTable`.

    Parameters
    ----------
    runs : one dict per reference absorption: ``rho_ref``, ``photons`` (launched), and per escaping photon
        ``r``, ``path`` (transport lengths), ``sin2_out``, ``scatterings``, ``weight`` (m exp(-rho_ref L*)).
    g, n : the medium the runs traced.

    Notes
    -----
    Balance heuristic (Veach & Guibas 1995, SIGGRAPH, "Optimally combining sampling techniques"): a photon
    of run k scores, at rho, x = w exp(-(rho - rho_k) L) N_k^-1 c_k(L) with c_k = N_k e^{-rho_k L} /
    sum_j N_j e^{-rho_j L}; the c_k sum to one, so the sum over all runs is unbiased for every rho >= min
    rho_k, and each rho draws mostly on the runs traced near it.
    """
    refs = np.array([float(r["rho_ref"]) for r in runs])
    nph = np.array([float(r["photons"]) for r in runs])
    r = np.concatenate([np.asarray(x["r"], float) for x in runs])
    L = np.concatenate([np.asarray(x["path"], float) for x in runs])
    lw = np.log(np.concatenate([np.asarray(x["weight"], float) for x in runs]))
    cam = camera_weight(np.concatenate([x["sin2_out"] for x in runs]),
                        np.concatenate([x["scatterings"] for x in runs]), g, s_max=s_max,
                        kp_transport=kp_transport)
    # ln g_p = ln w_p - ln sum_j N_j e^{-rho_j L}; the score at rho is g_p e^{-rho L}, since
    # x = w e^{-(rho - rho_k) L} c_k / N_k = w e^{-rho L} / sum_j N_j e^{-rho_j L}
    lg = lw - special.logsumexp(np.log(nph)[None, :] - L[:, None] * refs[None, :], axis=1)
    edges = np.geomspace(r_lo, r_hi, n_bins + 1)
    j = np.searchsorted(edges, r, side="right")  # 0: core, 1..J: bins, J + 1: beyond
    keep = j <= n_bins
    j, L, lg, cam = j[keep], L[keep], lg[keep], cam[keep]
    u = np.linspace(math.log(refs.min()), math.log(rho_hi), n_rho)
    D = {d: np.zeros((n_rho, n_bins + 1)) for d in DETECTIONS}
    V = {d: np.zeros((n_rho, n_bins + 1)) for d in DETECTIONS}
    for i, ui in enumerate(u):
        rho = math.exp(ui)
        for lo in range(0, L.size, chunk):
            sl = slice(lo, lo + chunk)
            x = np.exp(lg[sl] - rho * L[sl])
            for d, c in (("flux", 1.0), ("camera", cam[sl])):
                xc = x * c
                D[d][i] += np.bincount(j[sl], xc, minlength=n_bins + 1)
                V[d][i] += np.bincount(j[sl], xc * xc, minlength=n_bins + 1)
    area = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    centre = np.sqrt(edges[1:] * edges[:-1])
    ess_flux = np.where(V["flux"][:, 1:] > 0, D["flux"][:, 1:] ** 2 / np.maximum(V["flux"][:, 1:], 1e-300), 0.0)
    lnD: dict[str, np.ndarray] = {}
    lnV: dict[str, np.ndarray] = {}
    tail: dict[str, np.ndarray] = {}
    core: dict[str, np.ndarray] = {}
    for d in DETECTIONS:
        Dd = D[d][:, 1:].copy()
        Vd = V[d][:, 1:].copy()
        if d == "camera":  # the kernel's negative lobe can make a sparse bin's sum <= 0: floor it
            Dd = np.maximum(Dd, 0.1 * D["flux"][:, 1:])
        tl = np.zeros(Dd.shape, dtype=bool)
        for i in range(n_rho):
            rho = math.exp(u[i])
            good = np.flatnonzero((ess_flux[i] >= _ESS_TAIL) & (centre >= 1.0))
            if good.size == 0:
                good = np.flatnonzero(ess_flux[i] >= _ESS_TAIL)
            last = int(good[-1]) if good.size else n_bins - 1
            mu = math.sqrt(3.0 * rho * (1.0 + rho))  # diffusion asymptote exp(-mu r)/r^2 (docs/physics.md §3)
            # anchor: the amplitude of that asymptote over the last decade of good bins, weighted by ESS
            sel = good[centre[good] >= centre[last] / 10.0]
            dens = Dd[i, sel] / area[sel]
            amp = np.log(np.maximum(dens, 1e-300)) + mu * centre[sel] + 2.0 * np.log(centre[sel])
            a0 = float(np.average(amp, weights=ess_flux[i, sel])) if sel.size else 0.0
            far = np.arange(n_bins) > last
            Dd[i, far] = np.exp(a0 - mu * centre[far] - 2.0 * np.log(centre[far])) * area[far]
            Vd[i, far] = (_TAIL_REL_ERR * Dd[i, far]) ** 2
            tl[i] = far
        lnD[d] = np.log(np.maximum(Dd, 1e-300))
        lnV[d] = np.log(np.maximum(Vd, 1e-300))
        core[d] = D[d][:, 0]
        tail[d] = tl
    meta = {"s_max": s_max, "kp_transport": kp_transport, "ess_tail": _ESS_TAIL,
            "tail_rel_err": _TAIL_REL_ERR}
    return MCTable(g=float(g), n=float(n), kind=kind, seeds=tuple(int(s) for s in seeds), rho_refs=refs,
                   photons=nph.astype(np.int64), edges=edges, u=u, lnD=lnD, lnV=lnV, core=core, tail=tail,
                   meta=meta)


def annulus_from_moments(mean: np.ndarray, sd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Annuli [a, b] whose radii, uniform per area, have the given mean and standard deviation.

    With x = a/b: mean = b 2(1 + x + x^2)/(3(1 + x)) and <r^2> = b^2 (1 + x^2)/2; sd/mean falls
    monotonically from 1/sqrt(8) (a disc, x = 0) to 0 (a thin ring), so x follows by bisection (a spread
    above the disc's is taken as a disc).
    """
    m = np.asarray(mean, dtype=float)
    q = np.asarray(sd, dtype=float) / np.maximum(m, 1e-300)
    lo = np.zeros_like(m)
    hi = np.ones_like(m)

    def ratio(x: np.ndarray) -> np.ndarray:
        mb = 2.0 * (1.0 + x + x * x) / (3.0 * (1.0 + x))
        return np.sqrt(np.maximum((1.0 + x * x) / 2.0 - mb * mb, 0.0)) / mb

    for _ in range(60):
        mid = 0.5 * (lo + hi)
        big = ratio(mid) > q  # spread too large: the ring must be thinner (x larger)
        lo = np.where(big, mid, lo)
        hi = np.where(big, hi, mid)
    x = 0.5 * (lo + hi)
    b = m * 3.0 * (1.0 + x) / (2.0 * (1.0 + x + x * x))
    return x * b, b


class _Interp:
    """Cubic splines in ln rho of one table's ln D and ln V (one detection), evaluated for many rho."""

    def __init__(self, tab: MCTable, detection: str) -> None:
        self.tab = tab
        e = tab.edges
        self.edges = e
        self.e2 = e * e
        self.area = np.pi * (self.e2[1:] - self.e2[:-1])
        self.lc0 = 0.5 * (math.log(e[0]) + math.log(e[1]))  # ln of the first bin's geometric centre
        self.dl = math.log(e[1] / e[0])
        self.le0 = math.log(e[0])
        self.inv_de2 = 1.0 / (self.e2[1:] - self.e2[:-1])
        self.inv_area = 1.0 / (np.pi * (self.e2[1:] - self.e2[:-1]))
        self.J = e.size - 1
        J = self.J
        both = np.concatenate([tab.lnD[detection], tab.lnV[detection], np.log(np.maximum(
            tab.core[detection], 1e-300))[:, None]], axis=1)
        # splines in rho itself on the geometric knots: ln D(rho) is convex with curvature Var(L*) (a single
        # path is a straight line), where in ln rho it would bend like exp (large rho L*)
        self.knots = np.exp(tab.u)
        c = interpolate.CubicSpline(self.knots, both, axis=0).c  # (4, I - 1, 2J + 1) polynomial coefficients
        # Horner coefficients per interval, with bin j's ln D and ln V side by side: (I - 1, 4, J, 2)
        self.c = np.ascontiguousarray(np.stack([c[:, :, :J], c[:, :, J:2 * J]], axis=-1).transpose(1, 0, 2, 3))
        self.c_core = np.ascontiguousarray(c[:, :, 2 * J].T)  # (I - 1, 4)
        self.u0 = float(tab.u[0])
        self.du = float(tab.u[1] - tab.u[0])
        self.ni = tab.u.size - 1

    def _pos(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = (np.log(rho) - self.u0) / self.du
        i = np.clip(x.astype(np.intp), 0, self.ni - 1)
        return i, rho - self.knots[i]

    def cols(self, rho: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """D and V of bins lo..hi-1 at rho (n,): (n, hi - lo, 2), weight per launched photon."""
        i, h = self._pos(rho)
        c = self.c[i, :, lo:hi]  # (n, 4, k, 2)
        h = h[:, None, None]
        out = c[:, 0] * h
        out += c[:, 1]
        out *= h
        out += c[:, 2]
        out *= h
        out += c[:, 3]
        return np.exp(out, out=out)

    def core(self, rho: np.ndarray) -> np.ndarray:
        i, h = self._pos(rho)
        c = self.c_core[i]
        return np.exp(((c[:, 0] * h + c[:, 1]) * h + c[:, 2]) * h + c[:, 3])

    def at(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(D (n, J), V (n, J), core (n,)) at rho (n,), weight per launched photon."""
        dv = self.cols(rho, 0, self.J)
        return dv[..., 0], dv[..., 1], self.core(rho)

    def bin_of(self, x: np.ndarray) -> np.ndarray:
        """Index of the bin holding r* = x (clipped to the table)."""
        j = ((np.log(np.maximum(x, 1e-300)) - self.le0) * (1.0 / self.dl)).astype(np.intp)
        return np.clip(j, 0, self.J - 1)


# ---------------------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------------------


class MCTransportModel(PSFModel):
    """Pencil-beam reflectance of a semi-infinite medium by exact transport (Monte Carlo, scaled).

    Parameters ``(mua, musp)`` in 1/mm, as the dipole. Settings: ``g`` and ``n`` (a shipped table must
    exist: :func:`available_tables`), ``detection`` ("camera": what the rig's camera sees through the
    crossed analyzer; "flux": hemispherical exitance, the quantity of montecarlo.simulate and the
    diffusion models), ``table`` ("fit", or "world": the independent runs the simulated rig renders
    with), ``beam_waist_mm``.

    Support: mua/musp within the table's [rho_min, rho_max] (1e-3 to 10); outside it the profile is NaN, so
    fits see zero likelihood there (the prior's lower bound on mua is rho_min * musp).
    """

    name = "mc"
    param_names = ("mua", "musp")
    bounds = ((1e-4, 10.0), (0.05, 100.0))

    def __init__(self, *, g: float = 0.8, n: float = 1.4, detection: str = "camera", table: str = "fit",
                 beam_waist_mm: float = 0.0) -> None:
        super().__init__(beam_waist_mm=beam_waist_mm)
        self.n = _check_index(n)
        try:
            self.g = float(g)
        except (TypeError, ValueError) as err:
            raise InputError(f"g must be a number in (-1, 1), got {g!r}", name="g") from err
        if detection not in DETECTIONS:
            raise InputError(f"detection must be one of {DETECTIONS}, got {detection!r}", name="detection")
        self.detection = detection
        self.table_kind = table
        self.table = load_table(self.g, self.n, table)
        self._ip = _Interp(self.table, detection)
        self.rho_min, self.rho_max = self.table.rho_min, self.table.rho_max
        self.settings.update(g=self.g, n=self.n, detection=detection, table=table)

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

    def _annulus(self, a: np.ndarray, b: np.ndarray, t: np.ndarray, want_var: bool):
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
        else:  # only the bins the annuli cover: an offset common to both edges cancels
            lx = lab[None, :] + np.log(musp)[:, None]
            j = ((lx - ip.le0) * (1.0 / ip.dl)).astype(np.intp)
            lo, hi = max(int(j.min()), 0), min(int(j.max()) + 1, ip.J)
            dv = ip.cols(rr, lo, hi)
            c2, v2 = self._cumulative(dv[..., 0], np.zeros(len(rr)), x, dv[..., 1] if want_var else None,
                                      first=lo, log_x=lx)
        val = (c2[:, m:] - c2[:, :m]) * inv_area
        if not inside.all():
            val[~inside] = np.nan
        shape = t.shape[:-1] + (m,)
        if not want_var:
            return val.reshape(shape)
        assert v2 is not None
        var = np.maximum(v2[:, m:] - v2[:, :m], 0.0) * (inv_area * inv_area)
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
