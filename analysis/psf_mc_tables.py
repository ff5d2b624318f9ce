"""The scaling tables of :mod:`labrig.analysis.psf_mc` (its module notes, "Tables"): the camera's weight of
each photon, the tables made from Monte Carlo runs (:func:`tabulate`), shipped as package data and loaded
once per (g, n, kind) (:func:`load_table`), and their interpolation in ln rho and r* (:class:`TableInterpolator`)."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
from scipy import interpolate, special

from labrig.errors import InputError

TABLE_KINDS = ("fit", "world")  # two independent sets of runs: the fit model and the simulated world
DETECTIONS = ("camera", "flux")
#: sin^2 of the largest exit angle the camera estimator uses (45 degrees), docs/physics.md
CAMERA_S_MAX = 0.5
#: scatterings per transport length over which linear polarization is lost, in units of 1/(1 - g)
DEPOL_KP_TRANSPORT = 1.0
ESS_TAIL = 30.0  # table bins with fewer effective photons continue as the diffusion asymptote
TAIL_REL_ERR = 0.25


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
            good = np.flatnonzero((ess_flux[i] >= ESS_TAIL) & (centre >= 1.0))
            if good.size == 0:
                good = np.flatnonzero(ess_flux[i] >= ESS_TAIL)
            last = int(good[-1]) if good.size else n_bins - 1
            mu = math.sqrt(3.0 * rho * (1.0 + rho))  # diffusion asymptote exp(-mu r)/r^2 (docs/physics.md §3)
            # anchor: the amplitude of that asymptote over the last decade of good bins, weighted by ESS
            sel = good[centre[good] >= centre[last] / 10.0]
            dens = Dd[i, sel] / area[sel]
            amp = np.log(np.maximum(dens, 1e-300)) + mu * centre[sel] + 2.0 * np.log(centre[sel])
            a0 = float(np.average(amp, weights=ess_flux[i, sel])) if sel.size else 0.0
            far = np.arange(n_bins) > last
            Dd[i, far] = np.exp(a0 - mu * centre[far] - 2.0 * np.log(centre[far])) * area[far]
            Vd[i, far] = (TAIL_REL_ERR * Dd[i, far]) ** 2
            tl[i] = far
        lnD[d] = np.log(np.maximum(Dd, 1e-300))
        lnV[d] = np.log(np.maximum(Vd, 1e-300))
        core[d] = D[d][:, 0]
        tail[d] = tl
    meta = {"s_max": s_max, "kp_transport": kp_transport, "ess_tail": ESS_TAIL,
            "tail_rel_err": TAIL_REL_ERR}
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


class TableInterpolator:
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
