"""The scaling tables of :mod:`labrig.analysis.psf_mc` (its module notes, "Tables"): the camera's weight of
each photon, the tables made from Monte Carlo runs (:func:`tabulate`), shipped as package data and loaded
once per (g, n, kind) (:func:`load_table`), and their interpolation in ln rho and r* (:class:`TableInterpolator`)."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, replace
from importlib import resources
from typing import Any

import numpy as np
from scipy import interpolate, sparse, special

from labrig.errors import InputError

TABLE_KINDS = ("fit", "world")  # two independent sets of runs: the fit model and the simulated world
DETECTIONS = ("camera", "flux")
#: sin^2 of the largest exit angle the camera estimator uses (45 degrees), docs/physics.md
CAMERA_S_MAX = 0.5
#: scatterings per transport length over which linear polarization is lost, in units of 1/(1 - g)
DEPOL_KP_TRANSPORT = 1.0
ESS_TAIL = 30.0  # table bins with fewer effective photons continue as the diffusion asymptote
TAIL_REL_ERR = 0.25
#: the fit table's smoothing in ln r* (:func:`smooth_table`): Gaussian kernel sd, local polynomial degree, the
#: kernel cut at SMOOTH_CUT sds. Rule (docs/physics.md section 15): the smallest bandwidth on the grid
#: 0.1-0.5 whose Stein risk (:func:`smoothing_risk`) is within 0.03 of a bin's variance of its minimum, for
#: every shipped fit table and both detections (0.25; the risk is flat beyond, the far tail's bias grows)
SMOOTH_BANDWIDTH = 0.25
SMOOTH_DEGREE = 3
SMOOTH_CUT = 4.0
SMOOTH_MAX_REL = 0.5
#: The smoothed table's per-bin variance, in a fit's fingerprint (labrig.psf_archive) beside the bandwidth: a fit
#: stored under another bound gave other intervals and refits. 2026-12-25: V~_j = P_j^2 C_jj sum_k |R_jk|
#: (:func:`_ln_bound`); before, P_j sum_k |C_jk| P_k, which took a far bin's brighter neighbours into its variance.
SMOOTH_VARIANCE = "P_j^2 C_jj sum_k |R_jk|"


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


def _ln_bound(C: sparse.coo_matrix, n: int) -> np.ndarray:
    """ln (V~_j / P_j^2) per row j: the smoothed table's per-bin variance (:func:`smooth_table`) over P_j^2, from
    C = Cov(D~/P) (sparse, symmetric, (n, n)).

    V~_j = P_j^2 C_jj sum_k |R_jk| (R = C's correlations) bounds Cov(D~) = diag(P) C diag(P) in the Loewner order:
    for symmetric A and any positive v, diag(sum_k |A_jk| v_k / v_j) - A is positive semi-definite (Gershgorin's
    discs of diag(v)^-1 A diag(v), whose eigenvalues are A's: Horn & Johnson, Matrix Analysis, 2nd ed. 2013,
    sec. 6.1); here v = 1/sd(D~), which makes the bound invariant to any per-bin scale. The scale matters where D
    and its relative error are steep (large rho, far bins): v = 1 (the bound before 2026-12-25,
    V~_j = P_j sum_k |C_jk| P_k) let the brighter bins nearer the source into a far bin's variance, 2-130x a raw
    bin's at rho 0.5 and r* 5-12 (so the likelihood's model variance grew with rho there); with v = 1/sd it is
    0.9-1.8x (docs/physics.md section 15)."""
    d = np.zeros(n)
    on = C.row == C.col
    d[C.row[on]] = C.data[on]
    sd = np.sqrt(np.maximum(d, 1e-300))
    return np.log(sd * np.bincount(C.row, np.abs(C.data) / sd[C.col], minlength=n) + 1e-300)


def _smooth_row(lnD: np.ndarray, lnV: np.ndarray, tail: np.ndarray, dl: float, h: float, degree: int):
    """One ln rho row: (ln D~, ln V~, the smoothed bins, W (J, J) sparse, Var(y) and y = D/P) (see
    :func:`smooth_table`); the bins are uniform in ln r* (``dl`` wide), so the kernel is one band."""
    J = lnD.size
    s2 = np.exp(np.clip(lnV - 2.0 * lnD, -700.0, 700.0))  # the bins' relative variances V/D^2
    # smoothed (and smoothing others): bins with a relative error below SMOOTH_MAX_REL; the emptiest (a sparse core,
    # far bins at large rho) are kept as they are and left out of their neighbours' fits
    good = ~tail & (lnD > -600.0) & (s2 < SMOOTH_MAX_REL ** 2)
    w = int(SMOOTH_CUT * h / dl)
    off = np.arange(-w, w + 1)
    d = off * dl  # distance in ln r*
    src = np.arange(J)[:, None] + off[None, :]  # (J, 2w + 1)
    ok = (src >= 0) & (src < J)
    ok &= good[np.clip(src, 0, J - 1)] & good[:, None]
    # the kernel alone, no precision weights: weights 1/s2 from the same photons as the values they weight
    # correlate with them (a heavy photon raises D and V together) and bias sparse tables; unweighted, the
    # smoother has fixed coefficients
    K = np.where(ok, np.exp(-0.5 * (d / h) ** 2)[None, :], 0.0)
    X = d[:, None] ** np.arange(degree + 1)  # (o, p)
    # a target with too few filled bins within two bandwidths (a sparse far tail, the emptiest core bins) is
    # kept as it is: its row of W is the unit row
    lone = ok[:, np.abs(off) * dl <= 2.0 * h].sum(axis=1) < 2 * (degree + 1)
    K[lone] = 0.0
    K[lone, w] = 1.0
    A = np.einsum("to,op,oq->tpq", K, X, X)
    A[lone | ~good] = np.eye(degree + 1)  # rows not smoothed (kept as they are below)
    # the local fit's value at the target: e1' (X'KX)^-1 X'K (Fan & Gijbels 1996, Local Polynomial Modelling,
    # eq. 3.5), one row of the linear smoother W per target
    Wb = np.linalg.solve(A, (K[:, :, None] * X[None, :, :]).transpose(0, 2, 1))[:, 0, :]  # (t, o)
    W = sparse.csr_matrix((Wb[ok], (np.nonzero(ok)[0], src[ok])), shape=(J, J))
    # a pilot P: the same smoother on ln D (smooth, any bias of it is a smooth factor the next step restores);
    # then D~ = P W (D/P), linear in the photons' weights, unbiased wherever D/P is locally cubic
    lnP = np.where(good, W @ np.where(good, lnD, 0.0), lnD)
    y = np.where(good, np.exp(np.clip(lnD - lnP, -50.0, 50.0)), 0.0)
    vy = np.where(good, s2 * y * y, 0.0)  # Var(D/P) = V/P^2
    yt = W @ y
    keep = good & (yt > 0.0)  # (a ratio smoothed to <= 0 in a sparse row: that bin stays raw)
    C = (W @ sparse.diags(vy) @ W.T).tocoo()  # Cov(D~/P) = W diag(V/P^2) W'
    # Cov(D~) = diag(P) C diag(P) is bounded by V~_j = P_j^2 C_jj sum_k |R_jk|, R = C's correlations (_ln_bound)
    ln_rowsum = _ln_bound(C, J)
    outD, outV = lnD.copy(), lnV.copy()
    outD[keep] = lnP[keep] + np.log(yt[keep])
    outV[keep] = 2.0 * lnP[keep] + ln_rowsum[keep]
    return outD, outV, np.flatnonzero(keep), W, vy, y


def _smooth_rows(lnD: np.ndarray, lnV: np.ndarray, tail: np.ndarray, dl: float, h: float, degree: int,
                 chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(ln D~, ln V~) of every ln rho row at once: :func:`_smooth_row`'s smoother, row by row the same numbers to
    rounding (tests/psf/test_psf_mc_smooth.py holds them to it), done ``chunk`` rows at a time on (rows, J, 2w + 1)
    bands and one block-diagonal sparse product (a table's 81 rows in ~0.25 s of CPU instead of ~0.4 s). Two
    rearrangements of the same algebra: each row of W is e1' A^-1 X'K = (A^-1 e1)' X'K (A = X'KX symmetric), so one
    right-hand side is solved instead of 2w + 1; Cov = (W diag(vy)) W' is one sparse product."""
    I, J = lnD.shape
    outD, outV = lnD.copy(), lnV.copy()
    p = degree + 1
    w = int(SMOOTH_CUT * h / dl)
    off = np.arange(-w, w + 1)
    O = off.size
    d = off * dl
    src = np.arange(J)[:, None] + off[None, :]  # (J, O)
    srcc = np.clip(src, 0, J - 1)
    inside = (src >= 0) & (src < J)
    kern = np.exp(-0.5 * (d / h) ** 2)
    X = d[:, None] ** np.arange(p)  # (O, p)
    XX = (X[:, :, None] * X[:, None, :]).reshape(O, p * p)
    near = np.abs(off) * dl <= 2.0 * h
    for lo in range(0, I, chunk):
        sl = slice(lo, min(lo + chunk, I))
        lD, lV = lnD[sl], lnV[sl]
        n = lD.shape[0]
        s2 = np.exp(np.clip(lV - 2.0 * lD, -700.0, 700.0))
        good = ~tail[sl] & (lD > -600.0) & (s2 < SMOOTH_MAX_REL ** 2)  # as _smooth_row: the bins smoothed
        ok = inside[None] & good[:, srcc] & good[:, :, None]  # (n, J, O)
        K = np.where(ok, kern, 0.0)
        lone = ok[:, :, near].sum(axis=2) < 2 * p  # kept as they are: unit rows of W
        K[lone] = 0.0
        K[lone, w] = 1.0
        A = (K.reshape(-1, O) @ XX).reshape(n, J, p, p)
        A[lone | ~good] = np.eye(p)
        e1 = np.zeros((n, J, p, 1))
        e1[:, :, 0] = 1.0
        # the local fit's value at the target, e1' (X'KX)^-1 X'K (Fan & Gijbels 1996, eq. 3.5)
        Wb = K * (np.linalg.solve(A, e1)[..., 0] @ X.T)  # (n, J, O): W's band
        Wb[~ok] = 0.0
        lnP = np.where(good, np.einsum("ijo,ijo->ij", Wb, np.where(good, lD, 0.0)[:, srcc]), lD)
        y = np.where(good, np.exp(np.clip(lD - lnP, -50.0, 50.0)), 0.0)
        vy = np.where(good, s2 * y * y, 0.0)
        yt = np.einsum("ijo,ijo->ij", Wb, y[:, srcc])
        keep = good & (yt > 0.0)
        ii, tt, oo = np.nonzero(ok)
        N = n * J
        rows, cols, wv = ii * J + tt, ii * J + src[tt, oo], Wb[ii, tt, oo]
        Wv = sparse.csr_matrix((wv * vy.ravel()[cols], (rows, cols)), shape=(N, N))
        C = (Wv @ sparse.csr_matrix((wv, (cols, rows)), shape=(N, N))).tocoo()  # W diag(V/P^2) W', per row block
        ln_rowsum = _ln_bound(C, N)  # as _smooth_row: V~_j = P_j^2 C_jj sum_k |R_jk|
        oD, oV = outD[sl], outV[sl]
        oD[keep] = lnP[keep] + np.log(yt[keep])
        oV[keep] = 2.0 * lnP[keep] + ln_rowsum.reshape(n, J)[keep]
    return outD, outV


def _bin_width(tab: MCTable) -> float:
    le = np.log(tab.edges)
    dl = float(le[1] - le[0])
    if not np.allclose(np.diff(le), dl, rtol=1e-6):
        raise InputError("smoothing needs a table of geometric bins in r* (as tabulate makes)", name="table")
    return dl


def smooth_table(tab: MCTable, bandwidth: float = SMOOTH_BANDWIDTH, degree: int = SMOOTH_DEGREE,
                 detections: tuple[str, ...] | None = None) -> MCTable:
    """The table with each ln rho row of ln D smoothed in ln r* by a local polynomial (issue 15, item 5).

    Why: the data's annuli are integrated over the fine bins after scaling by musp, so a fit's derivatives
    d ln M / d ln musp read the density at the annuli's edges, fine bin by fine bin, and carry each bin's
    independent MC noise (+-0.3-0.8 per annulus): a per-theta variance cannot hold that. Smoothed over a scale
    (``bandwidth``, the Gaussian kernel's sd in ln r*) far above a posterior's width in ln musp, the table's
    error is nearly constant over the posterior, as a variance at the fit's theta assumes.

    How: per row, a local polynomial regression of degree ``degree`` in ln r* with a Gaussian kernel (no precision
    weights), a linear smoother W (Fan & Gijbels 1996, eq. 3.5), applied to y = D/P, P a pilot (the same smoother
    on ln D): D~ = P W y, linear in the photons' weights, so Cov(D~) = diag(P) C diag(P), C = W diag(V/P^2) W'. The
    smoothed bins are correlated over the kernel's width; the table keeps one variance per bin,
    V~_j = P_j^2 C_jj sum_k |R_jk| (R: C's correlations), whose diagonal bounds Cov(D~) in the Loewner order
    (:func:`_ln_bound`), so the fit's covariance F diag(V~) F' over the annuli bounds the smoothed table's
    F Cov(D~) F' from above (intervals conservative, not narrow). Bins with a relative error above
    SMOOTH_MAX_REL, bins with too few filled neighbours, bins continued by the diffusion
    asymptote (``tail``) and the core are kept as they are. The stored npz stays raw; :func:`load_table`
    smooths the fit tables when loading them. ``detections``: smooth (and keep) only these (a model reads one);
    None: all the table has.
    """
    try:
        h = float(bandwidth)
    except (TypeError, ValueError) as err:
        raise InputError(f"smoothing bandwidth must be a number (ln r*), got {bandwidth!r}",
                         name="smooth") from err
    if not (0.02 <= h <= 2.0):
        raise InputError(f"smoothing bandwidth must be within 0.02-2 in ln r* (the table's bins are "
                         f"{math.log(tab.edges[1] / tab.edges[0]):.3f} wide), got {bandwidth!r}; 0 for none",
                         name="smooth")
    if degree not in (1, 2, 3):
        raise InputError(f"smoothing degree must be 1, 2 or 3, got {degree!r}", name="degree")
    dl = _bin_width(tab)
    dets = tuple(tab.lnD) if detections is None else tuple(detections)
    for d in dets:
        if d not in tab.lnD:
            raise InputError(f"detection must be one of {tuple(tab.lnD)} (the table's), got {d!r}", name="detection")
    lnD: dict[str, np.ndarray] = {}
    lnV: dict[str, np.ndarray] = {}
    for d in dets:
        lnD[d], lnV[d] = _smooth_rows(tab.lnD[d], tab.lnV[d], tab.tail[d], dl, h, degree)
    meta = dict(tab.meta, smooth_bandwidth=h, smooth_degree=int(degree))
    return replace(tab, lnD=lnD, lnV=lnV, core={d: tab.core[d] for d in dets}, tail={d: tab.tail[d] for d in dets},
                   meta=meta)


def smoothing_risk(tab: MCTable, bandwidth: float, degree: int = SMOOTH_DEGREE, detection: str = "camera") -> float:
    """Stein's unbiased risk of the smoothed ln D per bin, in units of each bin's own variance, over the table's
    smoothed bins: mean of (y~ - y)^2/s2 - 1 + 2 W_jj (Stein 1981, Ann. Stat. 9:1135; for a linear smoother of
    independent Gaussian errors). 1 is no smoothing's risk; the bandwidth rule reads its minimum."""
    dl = _bin_width(tab)
    tot, num = 0.0, 0
    for i in range(tab.u.size):
        _, _, idx, W, vy, y = _smooth_row(tab.lnD[detection][i], tab.lnV[detection][i], tab.tail[detection][i],
                                          dl, float(bandwidth), degree)
        res = (W @ y - y)[idx]
        tot += float(np.sum(res * res / vy[idx]) - idx.size + 2.0 * W.diagonal()[idx].sum())
        num += idx.size
    return tot / max(num, 1)


def table_name(g: float, n: float, kind: str) -> str:
    return f"mc_g{g:.2f}_n{n:.3f}_{kind}.npz"


_TABLES: dict[tuple[float, float, str, float, str | None], MCTable] = {}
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


def load_table(g: float, n: float, kind: str = "fit", smooth: float | None = None,
               detection: str | None = None) -> MCTable:
    """The shipped table of (g, n) and ``kind`` ("fit" or "world"), cached; InputError naming the available
    ones when there is none. ``smooth``: the bandwidth in ln r* of :func:`smooth_table`, 0 for the raw table;
    None: the fit's tables smoothed by SMOOTH_BANDWIDTH, the world's raw (the world is the truth the simulated
    rig renders; its own error is made small by photons, docs/physics.md section 15). ``detection``: a smoothed
    table holds only that detection (smoothing is the cost of loading, paid per process: a model reads one);
    None: all of them. A raw table always holds all."""
    if kind not in TABLE_KINDS:
        raise InputError(f"table kind must be one of {TABLE_KINDS}, got {kind!r}", name="table")
    if detection is not None and detection not in DETECTIONS:
        raise InputError(f"detection must be one of {DETECTIONS}, got {detection!r}", name="detection")
    h = default_smoothing(kind) if smooth is None else smooth
    try:
        h = float(h)
    except (TypeError, ValueError) as err:
        raise InputError(f"smooth must be a bandwidth in ln r* (0: none), got {smooth!r}", name="smooth") from err
    gk, nk = round(float(g), 2), round(float(n), 3)
    key = (gk, nk, kind, h, None if h == 0.0 else detection)
    with _TABLES_LOCK:
        if key in _TABLES:
            return _TABLES[key]
        whole = _TABLES.get((gk, nk, kind, h, None))
    if h != 0.0:
        if whole is not None and detection is not None:  # all detections smoothed already: the one asked for
            tab = replace(whole, **{f: {detection: getattr(whole, f)[detection]}  # type: ignore[arg-type]
                                    for f in ("lnD", "lnV", "core", "tail")})
        else:
            tab = smooth_table(load_table(g, n, kind, 0.0), h, detections=None if detection is None else (detection,))
        with _TABLES_LOCK:
            _TABLES[key] = tab
        return tab
    res = resources.files("labrig.analysis").joinpath("psf_tables", table_name(gk, nk, kind))
    if not res.is_file():
        have = ", ".join(f"(g={a:g}, n={b:g})" for a, b in available_tables(kind)) or "none"
        raise InputError(f"no Monte Carlo table for g={g:g}, n={n:g} ({kind}); shipped: {have}. Make one with "
                         "python -m labrig.sim._make_psf_tables --g G --n N", name="g")
    with res.open("rb") as fh:
        tab = MCTable.load(fh)
    with _TABLES_LOCK:
        _TABLES[key] = tab
    return tab


def default_smoothing(kind: str) -> float:
    """The bandwidth :func:`load_table` smooths a table of ``kind`` with: the fit's SMOOTH_BANDWIDTH, the world's 0."""
    return SMOOTH_BANDWIDTH if kind == "fit" else 0.0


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
