"""Monte Carlo photon transport in layered turbid media (MCML-style): the suite's light-transport truth.

A pencil beam enters a stack of plane-parallel layers at normal incidence; photon packets take exponential
steps, lose ``mu_a / mu_t`` of their weight at each interaction, scatter by Henyey-Greenstein, meet every
boundary with unpolarized Fresnel reflection (total internal reflection included) and are ended by Russian
roulette (Wang, Jacques & Zheng 1995; MCML manual). The compiled loops live in :mod:`labrig.sim._mc_kernel`.

Two choices differ from MCML's, both unbiased, for less time to a given error (docs/physics.md §6,
docs/benchmarks.md "Monte Carlo at equal error"): Russian roulette starts, in each layer, below the weight a
packet keeps over ROULETTE_TRANSPORT_MFP transport mean free paths, within ROULETTE_RANGE, with survival
chance 0.2 (MCML: below 1e-4 with chance 0.1; :func:`roulette_thresholds`); and at a surface to the ambient
medium the transmitted part w (1 - R) is scored and the packet reflected with chance R (MCML: all or none by
one draw). ``roulette=MCML_ROULETTE, exit_scoring="all-or-none"`` gives MCML's estimator. The module (~620
lines) holds the public API, its checks and the batch driver of the kernels; the kernels are in their own.

Reproducibility: the photon budget is split into fixed batches; batch ``b`` is seeded from
``numpy.random.SeedSequence(seed, spawn_key=(b,))``, batches run in parallel (numba ``prange``) and are
summed in batch order, so a result depends on ``seed`` and the batch layout only, not on the thread count.

Examples
--------
>>> from labrig.sim.montecarlo import Layer, simulate
>>> res = simulate([Layer(mua=1.0, mus=9.0, g=0.75, n=1.0, thickness=0.2)], photons=20_000, seed=1)
>>> abs(res.Rd - 0.09739) < 4 * res.Rd_se   # MCML manual Table 6.1 (van de Hulst 1980)
True
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from labrig.errors import ConfigError

DEFAULT_BATCH_PHOTONS = 5_000  # photons per batch; fixed so results do not depend on the thread count
TARGET_BATCH_PHOTONS = 1_000  # photons per batch when stopping by target error (finer stops)
ROUND_BATCHES = 8  # batches of the first round of a target-error run
MIN_ROUND_BATCHES = 2  # fewest batches in a later round
ROUND_GROWTH = 4  # a later round has at most this many times the batches already run
ROULETTE_TRANSPORT_MFP = 15.0  # roulette below the weight kept over this many transport mfp (measured: see
ROULETTE_RANGE = (1e-4, 0.2)  # roulette_thresholds), the threshold clipped to this range
ROULETTE_CHANCE = 0.2  # survival chance of labrig's roulette
MCML_ROULETTE = (1e-4, 0.1)  # MCML's (weight threshold, survival chance) (MCML manual, roulette)
EXIT_SCORING = ("expected", "all-or-none")
TARGETS = ("Rd", "R_r")
DEFAULT_MAX_PHOTONS = 50_000_000  # upper bound on photons when stopping by target error


def _check_number(value: float, name: str, *, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, allow_inf: bool = False, fix: str = "") -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}. {fix}".strip(), source=name) from None
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ConfigError(f"{name} must be finite, got {v}. {fix}".strip(), source=name)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        op = ">" if lo_open else ">="
        raise ConfigError(f"{name} must be {op} {lo}, got {v}. {fix}".strip(), source=name)
    if hi is not None and v > hi:
        raise ConfigError(f"{name} must be <= {hi}, got {v}. {fix}".strip(), source=name)
    return v


@dataclass(frozen=True)
class Layer:
    """One homogeneous turbid layer.

    Parameters
    ----------
    mua : absorption coefficient, 1/mm (>= 0).
    mus : scattering coefficient, 1/mm (>= 0; mua + mus > 0).
    g : Henyey-Greenstein anisotropy, in (-1, 1).
    n : refractive index (>= 1).
    thickness : mm (> 0); ``math.inf`` for a semi-infinite bottom layer.
    """

    mua: float
    mus: float
    g: float
    n: float
    thickness: float = math.inf

    def __post_init__(self) -> None:
        _check_number(self.mua, "mua", lo=0.0, fix="Give the absorption coefficient in 1/mm.")
        _check_number(self.mus, "mus", lo=0.0, fix="Give the scattering coefficient in 1/mm.")
        if self.mua + self.mus <= 0.0:
            raise ConfigError("mua + mus must be > 0: a clear (non-interacting) layer is not supported; "
                              "give it a small mua.", source="mua")
        g = _check_number(self.g, "g", lo=-1.0, hi=1.0, fix="The anisotropy g lies in (-1, 1).")
        if abs(g) >= 1.0:
            raise ConfigError(f"g must lie strictly between -1 and 1, got {g}.", source="g")
        _check_number(self.n, "n", lo=1.0, fix="The refractive index is >= 1 (tissue ~1.33-1.45).")
        _check_number(self.thickness, "thickness", lo=0.0, lo_open=True, allow_inf=True,
                      fix="Give the thickness in mm, or math.inf (omit it) for a semi-infinite medium.")

    @property
    def mut(self) -> float:
        """Interaction coefficient mu_a + mu_s, 1/mm."""
        return self.mua + self.mus

    @property
    def musp(self) -> float:
        """Reduced scattering coefficient mu_s (1 - g), 1/mm."""
        return self.mus * (1.0 - self.g)


@dataclass(frozen=True)
class MCResult:
    """Tallies of one Monte Carlo run; reflectances are fractions of the incident power.

    Attributes
    ----------
    Rd, Rd_se : diffuse reflectance (specular excluded, as MCML) and its standard error.
    Rsp : specular reflectance at the top surface, ((n0 - n1)/(n0 + n1))^2.
    Tt, Tt_se : total transmittance (unscattered included) and its standard error.
    Tu : unscattered (ballistic) part of ``Tt``.
    A : absorbed fraction.
    photons : photons launched. seconds : wall time of the photon loops (includes numba compilation on the
        first call of a process that finds no cache).
    r_edges : (nr + 1,) radial bin edges, mm (empty when no radial bins were asked for).
    R_r, R_r_se : (nr,) reflectance per unit area, 1/mm^2, of photons leaving the top at radius r,
        and its standard error (from the spread between batches).
    T_r : (nr,) transmittance per unit area, 1/mm^2, at the bottom.
    exits : (k, 8) records of escaping photons: x, y, z (mm), ux, uy, uz (direction outside), weight,
        side (+1 top, -1 bottom); at most ``record`` per batch.
    batches : number of batches run. converged : target error reached (True when run by photon count).
    interactions_per_photon : mean number of absorption-scattering events per photon (the cost).
    Rd_se_batches : standard error of ``Rd`` from the spread of the per-batch estimates (inf with one batch),
        a check on ``Rd_se`` that assumes nothing about the per-photon scores.
    """

    Rd: float
    Rd_se: float
    Rsp: float
    Tt: float
    Tt_se: float
    Tu: float
    A: float
    photons: int
    seconds: float
    r_edges: np.ndarray = field(repr=False)
    R_r: np.ndarray = field(repr=False)
    R_r_se: np.ndarray = field(repr=False)
    T_r: np.ndarray = field(repr=False)
    exits: np.ndarray = field(repr=False)
    batches: int = 0
    converged: bool = True
    interactions_per_photon: float = 0.0
    Rd_se_batches: float = math.inf

    @property
    def r_mid(self) -> np.ndarray:
        """(nr,) bin centres, mm."""
        return 0.5 * (self.r_edges[1:] + self.r_edges[:-1])

    def to_json_dict(self) -> dict:
        """The ``labrig sim mc --json`` payload (plain floats and lists)."""
        out: dict = {
            "Rd": self.Rd, "Rd_se": self.Rd_se, "Rsp": self.Rsp, "Tt": self.Tt, "Tt_se": self.Tt_se,
            "Tu": self.Tu, "A": self.A, "photons": self.photons, "seconds": self.seconds,
            "batches": self.batches, "converged": self.converged,
        }
        if self.R_r.size:
            out["r_mm"] = self.r_mid.tolist()
            out["R_r"] = self.R_r.tolist()
            # one batch gives no spread: JSON null rather than Infinity
            out["R_r_se"] = [float(v) if math.isfinite(v) else None for v in self.R_r_se]
        return out


def radial_edges(radial_bins: int = 0, r_max: float | None = None,
                 r_edges: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """Radial bin edges (mm) from ``radial_bins`` and ``r_max`` (uniform) or explicit ``r_edges``.

    Returns
    -------
    (nr + 1,) float64 array, increasing, starting at >= 0; empty when no radial tally is asked for.
    """
    nr = check_int(radial_bins, "radial_bins", lo=0)
    if r_edges is not None:
        if nr or r_max is not None:
            raise ConfigError("give either r_edges or radial_bins with r_max, not both.", source="r_edges")
        e = np.asarray(r_edges, dtype=np.float64)
        if e.ndim != 1 or e.size < 2 or not np.all(np.isfinite(e)) or e[0] < 0 or np.any(np.diff(e) <= 0):
            raise ConfigError("r_edges must be at least two finite, strictly increasing radii >= 0 (mm).",
                              source="r_edges")
        return np.ascontiguousarray(e)
    if nr == 0:
        if r_max is not None:
            raise ConfigError("r_max needs radial_bins (the number of bins).", source="radial_bins")
        return np.zeros(0)
    if r_max is None:
        raise ConfigError("r_max (mm) is needed with radial_bins.", source="r_max")
    rm = _check_number(r_max, "r_max", lo=0.0, lo_open=True, fix="Give the outer radius in mm.")
    return np.linspace(0.0, rm, nr + 1)


def batch_seeds(seed: int, first: int, count: int) -> np.ndarray:
    """Seeds of batches ``first .. first + count - 1``: SeedSequence(seed, spawn_key=(b,)), one uint32 each.

    Returns
    -------
    (count,) int64 array.
    """
    out = np.empty(count, dtype=np.int64)
    for i in range(count):
        ss = np.random.SeedSequence(int(seed), spawn_key=(first + i,))
        out[i] = int(ss.generate_state(1, dtype=np.uint32)[0])
    return out


def check_int(value: object, name: str, *, lo: int) -> int:
    """Validate an integer option (``bool`` refused) that must be >= ``lo``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < lo:
        raise ConfigError(f"{name} must be an integer >= {lo}, got {value!r}.", source=name)
    return int(value)


def check_seed(seed: int) -> int:
    """Validate a master seed (a non-negative integer)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}.", source="seed")
    return int(seed)


def resolve_threads(threads: int | None) -> int:
    """Thread count: ``None`` means all numba threads (all cores)."""
    import numba

    top = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    if threads is None:
        return top
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or not 1 <= threads <= top:
        raise ConfigError(f"threads must be an integer in 1..{top}, got {threads!r}.", source="threads")
    return int(threads)


class _Threads:
    """Context manager setting numba's thread count and restoring it."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __enter__(self) -> None:
        import numba

        self.old = numba.get_num_threads()
        numba.set_num_threads(self.n)

    def __exit__(self, *exc: object) -> None:
        import numba

        numba.set_num_threads(self.old)


def _budget(photons: int | None, target_error: float | None, max_photons: int | None,
            batch_photons: int | None) -> tuple[int | None, float | None, int, int]:
    if (photons is None) == (target_error is None):
        raise ConfigError("give exactly one of photons (a count) or target_error (relative error on Rd).",
                          source="photons/target_error")
    if max_photons is None:
        max_photons = DEFAULT_MAX_PHOTONS
    max_photons = check_int(max_photons, "max_photons", lo=1)
    if batch_photons is None:  # a small max_photons gets smaller batches (of 10 or more), so its first round fits
        fit = int(max_photons) // ROUND_BATCHES
        batch_photons = (DEFAULT_BATCH_PHOTONS if target_error is None
                         else min(TARGET_BATCH_PHOTONS, fit) if fit >= 10 else TARGET_BATCH_PHOTONS)
    batch_photons = check_int(batch_photons, "batch_photons", lo=1)
    if photons is not None:
        photons = check_int(photons, "photons", lo=1)
    if target_error is not None:
        target_error = _check_number(target_error, "target_error", lo=0.0, lo_open=True, hi=1.0,
                                     fix="Give a relative standard error such as 0.01 (1 %).")
    return photons, target_error, int(max_photons), int(batch_photons)


def roulette_thresholds(layers: Sequence[Layer]) -> np.ndarray:
    """Roulette weight threshold per layer: a^(K n_tr), clipped to ROULETTE_RANGE.

    a = mu_s / mu_t is the weight a packet keeps at an interaction and n_tr = mu_t / (mu_a + mu_s') the number
    of interactions per transport mean free path, so a^(K n_tr) is the weight left after K = ROULETTE_TRANSPORT_MFP
    transport mean free paths. Any threshold keeps roulette unbiased; this one was chosen by measurement
    (bench/mc_equal_error.py, docs/benchmarks.md): in weakly absorbing media (a^n_tr near 1) photons reach far
    at high weight and a high threshold saves most of the cost of their long tails, while in strongly
    absorbing media the far R(r) is carried by low-weight photons that a high threshold would roulette often.

    Returns
    -------
    (len(layers),) float64 array.
    """
    lo, hi = ROULETTE_RANGE
    out = np.empty(len(layers))
    for i, la in enumerate(layers):
        a = la.mus / la.mut
        n_tr = la.mut / (la.mua + la.musp)
        out[i] = min(hi, max(lo, a ** (ROULETTE_TRANSPORT_MFP * n_tr))) if a > 0.0 else lo
    return out


def estimator_options(roulette: tuple[float, float] | None = None, exit_scoring: str = "expected",
                      target_on: str = "Rd") -> tuple[float | None, float, int, str]:
    """Validate the estimator options of :func:`simulate`: (threshold or None for :func:`roulette_thresholds`,
    survival chance, expected_exit 0/1, target_on)."""
    if exit_scoring not in EXIT_SCORING:
        raise ConfigError(f"exit_scoring must be one of {', '.join(EXIT_SCORING)}, got {exit_scoring!r}.",
                          source="exit_scoring")
    if target_on not in TARGETS:
        raise ConfigError(f"target_on must be one of {', '.join(TARGETS)}, got {target_on!r}.", source="target_on")
    if roulette is None:
        return None, ROULETTE_CHANCE, int(exit_scoring == "expected"), target_on
    try:
        w_r, p_r = roulette
    except (TypeError, ValueError):
        raise ConfigError(f"roulette must be a pair (weight threshold, survival chance), got {roulette!r}; "
                          f"MCML's is {MCML_ROULETTE}.", source="roulette") from None
    w_r = _check_number(w_r, "roulette threshold", lo=0.0, lo_open=True, hi=1.0,
                        fix="Give a weight in (0, 1], e.g. 0.2 (MCML: 1e-4).")
    p_r = _check_number(p_r, "roulette chance", lo=0.0, lo_open=True, hi=1.0,
                        fix="Give a survival chance in (0, 1], e.g. 0.2 (MCML: 0.1).")
    return w_r, p_r, int(exit_scoring == "expected"), target_on


def roulette_array(layers: Sequence[Layer], w_r: float | None) -> np.ndarray:
    """Per-layer roulette thresholds for the kernel: ``w_r`` everywhere, or :func:`roulette_thresholds`."""
    if w_r is None:
        return roulette_thresholds(layers)
    return np.full(len(layers), float(w_r))


def next_round(done: int, rel: float, target: float, cap: int) -> int:
    """Batches of the next round of a target-error run, at most ``cap`` (0: the cap is reached, stop).

    ``done`` batches give relative standard error ``rel``; a standard error falls as 1/sqrt(photons), so about
    done (rel/target)^2 batches reach the target: the next round brings the total to 1.05 times that, with at
    least MIN_ROUND_BATCHES and at most ROUND_GROWTH x done (an early estimate of rel is itself noisy). The rule sees
    only the tallies, so rounds, and hence results, do not depend on the thread count or the cluster.
    """
    if done == 0:
        nb = ROUND_BATCHES
    elif not math.isfinite(rel) or rel <= 0.0:
        nb = ROUND_GROWTH * done
    elif rel / target > math.sqrt((ROUND_GROWTH + 1) / 1.05):  # far from the target: the growth cap (no overflow)
        nb = ROUND_GROWTH * done
    else:
        nb = math.ceil(1.05 * done * (rel / target) ** 2) - done
        nb = min(max(nb, MIN_ROUND_BATCHES), ROUND_GROWTH * done)
    return max(0, min(nb, cap))


def check_target_bins(target_on: str, target_error: float | None, edges: np.ndarray) -> None:
    """A target on R(r) needs radial bins."""
    if target_error is not None and target_on == "R_r" and edges.size < 2:
        raise ConfigError("target_on='R_r' needs radial bins (radial_bins with r_max, or r_edges).",
                          source="target_on")


def current_error(scal: np.ndarray, rr: np.ndarray, per: int, target_on: str) -> float:
    """Relative standard error of the run so far: Rd's (per-photon moments) or the median over R(r)'s bins
    (spread between batches; a bin no photon reached counts as infinite)."""
    n = scal.shape[0] * per
    tot = scal[:, :2].sum(axis=0)
    if target_on == "Rd":
        rd = tot[0] / n
        se = math.sqrt(max(tot[1] / n - rd * rd, 0.0) / n)
        return se / rd if rd > 0.0 else math.inf
    if rr.shape[1] == 0:
        raise ConfigError("target_on='R_r' needs radial bins (radial_bins with r_max, or r_edges).",
                          source="target_on")
    if rr.shape[0] < 2:
        return math.inf
    m = rr.mean(axis=0)
    se = rr.std(axis=0, ddof=1) / math.sqrt(rr.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(m > 0, se / np.where(m > 0, m, 1.0), np.inf)
    return float(np.median(rel))


def simulate(layers: Sequence[Layer] | Layer, *, n_above: float = 1.0, n_below: float = 1.0,
             photons: int | None = None, target_error: float | None = None, max_photons: int | None = None,
             seed: int = 0, radial_bins: int = 0, r_max: float | None = None,
             r_edges: Sequence[float] | np.ndarray | None = None, record: int = 0, beam_waist_mm: float = 0.0,
             threads: int | None = None, batch_photons: int | None = None,
             roulette: tuple[float, float] | None = None, exit_scoring: str = "expected",
             target_on: str = "Rd") -> MCResult:
    """Pencil (or Gaussian) beam at normal incidence on a layer stack: total and radially resolved reflectance.

    Parameters
    ----------
    layers : one :class:`Layer` or a top-to-bottom sequence; only the last may be semi-infinite.
    n_above, n_below : refractive index of the ambient media above and below (>= 1).
    photons : photons to launch (rounded up to whole batches), or
    target_error : stop when the relative standard error of ``Rd`` (or of R(r), ``target_on``) is at most this,
        checked after each round of batches (:func:`next_round` sizes the rounds), or at ``max_photons``.
    seed : master seed (non-negative integer).
    radial_bins, r_max : number of radial bins of width ``r_max / radial_bins`` (mm) for R(r) and T(r), or
    r_edges : (nr + 1,) increasing bin edges, mm (instead of ``radial_bins``/``r_max``).
    record : exit records kept per batch (positions and directions, for imaging).
    beam_waist_mm : 1/e^2 intensity radius w of a Gaussian beam (0: pencil beam); the intensity
        exp(-2 r^2 / w^2) is a normal distribution of the entry point with sigma = w / 2 per axis, so the
        radial tallies are then the pencil-beam response convolved with the beam (MCML manual ch. 7 does
        this convolution afterwards; sampling the entry point does it exactly).
    threads : numba threads (default all cores); results do not depend on it.
    batch_photons : photons per batch (default ``DEFAULT_BATCH_PHOTONS``, with ``target_error``
        ``TARGET_BATCH_PHOTONS``); results depend on it.
    roulette : (weight threshold, survival chance) of Russian roulette in every layer; default None:
        :func:`roulette_thresholds` with chance ``ROULETTE_CHANCE``; MCML's is ``MCML_ROULETTE``.
    exit_scoring : "expected" (default): at a surface to the ambient medium score the transmitted part
        w (1 - R) and reflect the packet with chance R; "all-or-none": MCML's single draw.
    target_on : "Rd" (default) or "R_r": the median relative standard error over the radial bins.

    Returns
    -------
    MCResult

    Notes
    -----
    Standard errors: ``Rd_se = sqrt((<w^2> - <w>^2) / N)`` from per-photon first and second moments of the
    escaping weight (the standard error of a mean of independent scores; with "expected" exit scoring a photon's
    score is the sum of its partial exits); ``R_r_se`` from the spread of per-batch estimates. Exit records:
    with "expected" exit scoring one photon may leave several, each with the weight it scored.
    """
    from labrig.sim import _mc_kernel as k

    if isinstance(layers, Layer):
        layers = [layers]
    layers = list(layers)
    if not layers or not all(isinstance(la, Layer) for la in layers):
        raise ConfigError("layers must be a Layer or a non-empty sequence of Layer objects.", source="layers")
    for i, la in enumerate(layers[:-1]):
        if math.isinf(la.thickness):
            raise ConfigError(f"layer {i} is semi-infinite but is not the last layer; "
                              "give it a thickness in mm.", source="layers")
    if math.isinf(layers[-1].thickness) and layers[-1].mua <= 0.0:
        # A photon in a non-absorbing half-space returns to the surface, but its expected path length is
        # infinite (the first-return time of a random walk has a heavy tail): the run would not end.
        raise ConfigError("the semi-infinite bottom layer has mua = 0, where photons can wander for unbounded "
                          "time; give it mua > 0 (e.g. 1e-4 /mm) or a finite thickness.", source="mua")
    n_above = _check_number(n_above, "n_above", lo=1.0, fix="Ambient index is >= 1 (air 1.0).")
    n_below = _check_number(n_below, "n_below", lo=1.0, fix="Ambient index is >= 1 (air 1.0).")
    seed = check_seed(seed)
    photons, target_error, max_photons, bp = _budget(photons, target_error, max_photons, batch_photons)
    w_roul, p_roul, exp_exit, target_on = estimator_options(roulette, exit_scoring, target_on)
    nthreads = resolve_threads(threads)
    edges = radial_edges(radial_bins, r_max, r_edges)
    nr = max(edges.size - 1, 0)
    check_target_bins(target_on, target_error, edges)
    record = check_int(record, "record", lo=0)
    waist = _check_number(beam_waist_mm, "beam_waist_mm", lo=0.0, fix="Give the 1/e^2 beam radius in mm (0: pencil).")

    zb = np.zeros(len(layers) + 1)
    zb[1:] = np.cumsum([la.thickness for la in layers])
    mua = np.array([la.mua for la in layers], dtype=np.float64)
    mus = np.array([la.mus for la in layers], dtype=np.float64)
    gg = np.array([la.g for la in layers], dtype=np.float64)
    nn = np.array([la.n for la in layers], dtype=np.float64)
    w_arr = roulette_array(layers, w_roul)

    if photons is not None:
        nb_total = max(1, -(-photons // bp))
        per = -(-photons // nb_total)
        rounds = [nb_total]
    else:
        per = bp
        rounds = []
    scal_all: list[np.ndarray] = []
    rr_all: list[np.ndarray] = []
    tr_all: list[np.ndarray] = []
    rec_all: list[np.ndarray] = []
    done = 0
    seconds = 0.0
    converged = photons is not None
    rel = math.inf
    while True:
        if photons is not None:
            nb = rounds.pop(0)
        else:
            nb = next_round(done, rel, target_error, max_photons // per - done)  # type: ignore[arg-type]
            if nb == 0:
                break
        seeds = batch_seeds(seed, done, nb)
        scal = np.zeros((nb, 7))
        rr = np.zeros((nb, nr))
        tr = np.zeros((nb, nr))
        rec = np.zeros((nb, int(record), k.REC_FIELDS))
        nrec = np.zeros(nb, dtype=np.int64)
        with _Threads(nthreads):
            t0 = time.perf_counter()
            k.run_layered(seeds, np.int64(per), zb, mua, mus, gg, nn, float(n_above), float(n_below),
                          0.5 * waist, edges, scal, rr, tr, rec, nrec, w_arr, float(p_roul), np.int64(exp_exit))
            seconds += time.perf_counter() - t0
        scal_all.append(scal)
        rr_all.append(rr)
        tr_all.append(tr)
        for b in range(nb):
            rec_all.append(rec[b, : nrec[b]])
        done += nb
        if photons is not None:
            break
        rel = current_error(np.concatenate(scal_all), np.concatenate(rr_all), per, target_on)
        if rel <= target_error:  # type: ignore[operator]
            converged = True
            break
    if not scal_all:
        raise ConfigError(f"max_photons ({max_photons}) is below one round of {ROUND_BATCHES} batches of {per} "
                          "photons; raise it or lower batch_photons.", source="max_photons")
    return _assemble(np.concatenate(scal_all), np.concatenate(rr_all), np.concatenate(tr_all), rec_all,
                     per, edges, layers, n_above, seconds, converged)


def _assemble(scal: np.ndarray, rr: np.ndarray, tr: np.ndarray, rec_all: list[np.ndarray], per: int,
              edges: np.ndarray, layers: list[Layer], n_above: float, seconds: float,
              converged: bool) -> MCResult:
    nb = scal.shape[0]
    n = nb * per
    tot = scal.sum(axis=0)
    rd = tot[0] / n
    tt = tot[2] / n
    # standard error of a mean from per-photon moments: sqrt((E[w^2] - E[w]^2) / N)
    rd_se = math.sqrt(max(tot[1] / n - rd * rd, 0.0) / n)
    tt_se = math.sqrt(max(tot[3] / n - tt * tt, 0.0) / n)
    r0 = (n_above - layers[0].n) / (n_above + layers[0].n)
    nr = max(edges.size - 1, 0)
    area = math.pi * (edges[1:] ** 2 - edges[:-1] ** 2)  # annulus area, mm^2
    if nr:
        per_batch = rr / (per * area)  # (nb, nr) 1/mm^2
        r_r = rr.sum(axis=0) / (n * area)
        r_r_se = per_batch.std(axis=0, ddof=1) / math.sqrt(nb) if nb > 1 else np.full(nr, np.inf)
        t_r = tr.sum(axis=0) / (n * area)
    else:
        r_r = r_r_se = t_r = np.zeros(0)
    exits = np.concatenate(rec_all) if rec_all else np.zeros((0, 8))
    rd_b = scal[:, 0] / per
    rd_se_b = float(rd_b.std(ddof=1) / math.sqrt(nb)) if nb > 1 else math.inf
    for name, val in (("Rd", rd), ("Tt", tt), ("A", tot[5] / n)):
        if not math.isfinite(val):
            raise ConfigError(f"the simulation produced a non-finite {name}; check the layer parameters.",
                              source="layers")
    return MCResult(Rd=float(rd), Rd_se=float(rd_se), Rsp=float(r0 * r0), Tt=float(tt), Tt_se=float(tt_se),
                    Tu=float(tot[4] / n), A=float(tot[5] / n), photons=int(n), seconds=float(seconds),
                    interactions_per_photon=float(tot[6] / n), Rd_se_batches=rd_se_b,
                    r_edges=edges, R_r=r_r, R_r_se=r_r_se, T_r=t_r, exits=exits, batches=int(nb),
                    converged=bool(converged))


@dataclass(frozen=True)
class HalfSpaceRecords:
    """Escaping photons of a scaling run (:func:`halfspace_records`), lengths in transport mean free paths.

    Attributes
    ----------
    g, n : anisotropy and refractive index of the half-space (ambient 1).
    rho_ref : reference absorption mua/musp the photons were traced with.
    photons : photons launched.
    r, path : (k,) exit radius and path length, in units of 1/musp (r* = r musp, L* = L musp).
    sin2_out : (k,) sin^2 of the exit angle outside (0: along the normal).
    scatterings : (k,) scattering events before escape.
    weight : (k,) weight at exit, m exp(-rho_ref L*) with m the launch weight times roulette factors.
    """

    g: float
    n: float
    rho_ref: float
    photons: int
    r: np.ndarray = field(repr=False)
    path: np.ndarray = field(repr=False)
    sin2_out: np.ndarray = field(repr=False)
    scatterings: np.ndarray = field(repr=False)
    weight: np.ndarray = field(repr=False)


def halfspace_records(g: float, n: float, rho_ref: float, *, photons: int, seed: int = 0,
                      threads: int | None = None, batch_photons: int | None = None) -> HalfSpaceRecords:
    """Trace a pencil beam into a semi-infinite medium and record every escaping photon (scaling run).

    The medium is fixed by ``g``, ``n`` and the reference absorption ``rho_ref = mua/musp`` alone: lengths
    scale with 1/musp, so one run serves every (mua, musp) with mua/musp >= rho_ref by reweighting each
    photon by exp(-(mua/musp - rho_ref) L*) (docs/physics.md, "Exact transport by scaling").

    Parameters
    ----------
    g : Henyey-Greenstein anisotropy in (-1, 1).
    n : refractive index of the medium (>= 1), under air.
    rho_ref : reference absorption mua/musp, > 0 (a half-space with no absorption never ends a run).
    photons : photons to launch (rounded up to whole batches).
    seed : master seed; batch b is seeded from SeedSequence(seed, spawn_key=(b,)) as in :func:`simulate`.
    threads, batch_photons : as in :func:`simulate`.

    Returns
    -------
    HalfSpaceRecords
    """
    from labrig.sim import _mc_kernel as k

    la = Layer(mua=float(rho_ref) * (1.0 - float(g)), mus=1.0, g=g, n=n)  # validates g, n, rho_ref >= 0
    if la.mua <= 0.0:
        raise ConfigError("rho_ref must be > 0: a half-space with no absorption never ends a run.",
                          source="rho_ref")
    seed = check_seed(seed)
    photons_i, _, _, bp = _budget(photons, None, None, batch_photons)
    assert photons_i is not None
    nb = max(1, -(-photons_i // bp))
    per = -(-photons_i // nb)
    seeds = batch_seeds(seed, 0, nb)
    rec = np.zeros((nb, per, k.HALF_FIELDS))
    nrec = np.zeros(nb, dtype=np.int64)
    with _Threads(resolve_threads(threads)):
        k.run_halfspace(seeds, np.int64(per), float(g), float(n), float(la.mua), rec, nrec)
    rows = np.concatenate([rec[b, : nrec[b]] for b in range(nb)])
    tr = 1.0 - float(g)  # scattering lengths -> transport lengths: x* = x musp = x mus (1 - g)
    return HalfSpaceRecords(g=float(g), n=float(n), rho_ref=float(rho_ref), photons=int(nb * per),
                            r=rows[:, 0] * tr, path=rows[:, 1] * tr, sin2_out=rows[:, 2],
                            scatterings=rows[:, 3], weight=rows[:, 4])
