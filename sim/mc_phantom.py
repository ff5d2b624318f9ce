"""Numerical phantoms with wrinkle-like cuts, rendered by Monte Carlo light transport, and their PSFs.

The paper's numerical phantoms (Tsumura et al., "Image-Based Control of Skin Translucency", Figs. 6-7): a
turbid block whose top surface carries the same cuts for every scattering level, lit by a collimated beam
from 45 degrees and seen from 0 degrees by an orthographic camera. Photons enter and leave through the real
cut surface: refraction by Snell's law and Fresnel reflection (all-or-none, total internal reflection
included) at the local normal, specular interreflection between the walls of a cut in the air.

Geometry and conventions
------------------------
- x runs across the cuts (image columns), y along them (image rows), z down into the block; the flat top is
  z = 0 and a cut is a groove of depth ``depth_mm``: V (two planes) or U (half-ellipse, as a polyline).
- The field of view is ``shape[1] * pixel_mm`` by ``shape[0] * pixel_mm`` and the scene is periodic with that
  period in x and y (an endless tiling of the field): no light is lost at the field's edges and the image is
  the circular convolution the translucency tools' FFTs assume. Keep cuts several diffusion lengths from the
  field's left and right edges if a non-periodic scene is wanted.
- The beam comes from the -x side at ``incidence_deg`` from the vertical (negative: from the +x side) and
  is uniform over the horizontal plane.

Estimator (what a pixel holds)
------------------------------
A pixel holds the radiance factor towards the camera, ``pi * L / E``: L the radiance leaving the surface
straight up, E the irradiance on the horizontal plane; a white Lambertian flat surface gives 1. Subsurface
light only: the specular reflection of the beam is not imaged (it is what the polarization split removes);
singly scattered light is included (a real crossed-polarizer image holds only part of it). Since the scene
is invariant along the cuts, the rows are averaged by default (``average_along_cuts``).
- ``estimator="nee"`` (default): next-event estimation. At every scattering event with weight W (after
  absorption) and each distinct surface normal, the internal direction v that refracts into the camera
  direction through that normal is known; the event adds W p_HG(u.v) e^{-mu_t L} T (cos_out / (n^2 cos_in))
  (per steradian outside; the last factor is the refraction's solid-angle change, from n^2 cos dOmega being
  conserved) at the pixel where the ray v first meets the surface, if it meets it on a piece with that
  normal. This leaves out light whose last scattering is followed by a reflection (internal, or in the air
  off the opposite wall of a cut) or a re-entry before it reaches the camera (about 6 % of the light in the
  cuts, none on flat ground); those photons are added by the analog cone tally below, so that the image
  is an estimate of every path (next-event part ``nee`` plus analog part ``tail``).
- ``estimator="cone"``: analog: photons escaping within ``cone_deg`` of the camera direction, weighted by
  1 / (cone solid angle), at their last surface point. Includes every path; much noisier; averages the
  radiance over the cone. The analog image is always returned as ``cone`` (``estimator="both"`` is the
  same as "nee" and kept for clarity in comparisons).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from labrig.errors import ConfigError
from labrig.sim.montecarlo import (
    Layer,
    MCResult,
    _check_number,
    _Threads,
    batch_seeds,
    check_int,
    check_seed,
    resolve_threads,
    simulate,
)

PHANTOM_BATCH_PHOTONS = 5_000
PHANTOM_ROUND_BATCHES = 16


@dataclass(frozen=True)
class Cut:
    """One wrinkle-like groove running along y.

    Parameters
    ----------
    center_mm : x of the groove's axis, mm, inside the field.
    width_mm : opening width at the top surface, mm (> 0).
    depth_mm : depth below the flat top, mm (> 0).
    shape : "V" (two planes) or "U" (half-ellipse approximated by ``segments`` planes).
    segments : number of planar pieces of a U groove (>= 2); ignored for V.
    """

    center_mm: float
    width_mm: float
    depth_mm: float
    shape: str = "V"
    segments: int = 8

    def __post_init__(self) -> None:
        _check_number(self.center_mm, "center_mm", fix="Give the groove's axis position in mm.")
        _check_number(self.width_mm, "width_mm", lo=0.0, lo_open=True, fix="Give the opening width in mm.")
        _check_number(self.depth_mm, "depth_mm", lo=0.0, lo_open=True, fix="Give the groove depth in mm.")
        if self.shape not in ("V", "U"):
            raise ConfigError(f"shape must be 'V' or 'U', got {self.shape!r}.", source="shape")
        check_int(self.segments, "segments", lo=2)

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """Profile knots (x mm, depth mm) from the left edge to the right edge of the groove."""
        h = 0.5 * self.width_mm
        if self.shape == "V":
            return (np.array([self.center_mm - h, self.center_mm, self.center_mm + h]),
                    np.array([0.0, self.depth_mm, 0.0]))
        # half-ellipse z = D sin(phi), x = c - h cos(phi), phi in [0, pi], equal angle steps
        phi = np.linspace(0.0, math.pi, self.segments + 1)
        xs = self.center_mm - h * np.cos(phi)
        zs = self.depth_mm * np.sin(phi)
        zs[0] = zs[-1] = 0.0
        return xs, zs


@dataclass(frozen=True)
class CutGeometry:
    """The surface of a phantom: a flat top with non-overlapping cuts (the same for every medium)."""

    cuts: tuple[Cut, ...]

    def __post_init__(self) -> None:
        if not all(isinstance(c, Cut) for c in self.cuts):
            raise ConfigError("cuts must be a tuple of Cut objects.", source="cuts")
        spans = sorted((c.center_mm - c.width_mm / 2, c.center_mm + c.width_mm / 2) for c in self.cuts)
        for (_, r0), (l1, _) in zip(spans, spans[1:], strict=False):
            if l1 < r0:
                raise ConfigError("cuts overlap; space their centres by at least half the sum of their widths.",
                                  source="cuts")

    def profile(self, field_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Knots of the periodic profile over [0, field_mm]: (m,) x in mm (increasing) and (m,) depth in mm."""
        xs = [0.0]
        zs = [0.0]
        for c in sorted(self.cuts, key=lambda c: c.center_mm):
            kx, kz = c.knots()
            if kx[0] <= 0.0 or kx[-1] >= field_mm:
                raise ConfigError(f"the cut at {c.center_mm} mm (width {c.width_mm} mm) does not lie inside the "
                                  f"field [0, {field_mm}] mm; move it or widen the field (shape * pixel_mm).",
                                  source="cuts")
            if kx[0] > xs[-1]:
                xs.append(float(kx[0]))
                zs.append(0.0)
            xs.extend(kx[1:].tolist())
            zs.extend(kz[1:].tolist())
        if xs[-1] < field_mm:
            xs.append(field_mm)
            zs.append(0.0)
        x = np.asarray(xs, dtype=np.float64)
        z = np.asarray(zs, dtype=np.float64)
        keep = np.concatenate([[True], np.diff(x) > 1e-12])  # drop zero-length pieces
        return np.ascontiguousarray(x[keep]), np.ascontiguousarray(z[keep])

    def depth(self, x_mm: np.ndarray, field_mm: float) -> np.ndarray:
        """Surface depth s(x), mm, at ``x_mm`` (any shape), periodic with ``field_mm``."""
        xk, zk = self.profile(field_mm)
        return np.interp(np.mod(x_mm, field_mm), xk, zk)


def wrinkle_cuts(field_mm: float, widths_mm: Sequence[float] = (0.4, 0.8, 1.2),
                 depths_mm: Sequence[float] = (0.2, 0.4, 0.6), shape: str = "V") -> CutGeometry:
    """Evenly spaced cuts of growing width and depth across a field, like the paper's phantoms.

    The cut centres are at (i + 1) field / (k + 1) for k cuts.
    """
    field_mm = _check_number(field_mm, "field_mm", lo=0.0, lo_open=True, fix="Give the field width in mm.")
    if len(widths_mm) != len(depths_mm) or not widths_mm:
        raise ConfigError("widths_mm and depths_mm must be non-empty and of the same length.", source="widths_mm")
    k = len(widths_mm)
    cuts = tuple(Cut((i + 1) * field_mm / (k + 1), float(w), float(d), shape)
                 for i, (w, d) in enumerate(zip(widths_mm, depths_mm, strict=True)))
    return CutGeometry(cuts)


@dataclass(frozen=True)
class PhantomImage:
    """A rendered phantom.

    Attributes
    ----------
    image : (ny, nx) radiance factor towards the camera (pi L / E), from the chosen estimator.
    se : (ny, nx) standard error of ``image`` (spread between batches).
    cone : (ny, nx) the analog cone estimate of every path.
    nee : (ny, nx) the next-event part (zeros when estimator is "cone").
    tail : (ny, nx) the analog cone estimate of the paths the next-event part leaves out; with
        estimator "nee", ``image = nee + tail``.
    pixel_mm : pixel size, mm. x_mm : (nx,) column centres, mm. depth_mm : (nx,) surface depth per column.
    specular, diffuse, absorbed : fractions of the incident power leaving as specular reflection, leaving
        after entering the block, and absorbed.
    photons, seconds, events_per_photon : the run's size and cost.
    """

    image: np.ndarray = field(repr=False)
    se: np.ndarray = field(repr=False)
    cone: np.ndarray = field(repr=False)
    nee: np.ndarray = field(repr=False)
    tail: np.ndarray = field(repr=False)
    pixel_mm: float
    x_mm: np.ndarray = field(repr=False)
    depth_mm: np.ndarray = field(repr=False)
    specular: float
    diffuse: float
    absorbed: float
    photons: int
    seconds: float
    events_per_photon: float

    def __array__(self, dtype=None, copy=None) -> np.ndarray:  # np.asarray(phantom) is its image
        return self.image if dtype is None else self.image.astype(dtype)


def _batch_se(s: np.ndarray, q: np.ndarray, nb: int) -> np.ndarray:
    """Standard error of the mean batch from the sum ``s`` and the sum of squares ``q`` of ``nb`` batches."""
    mean_b = s / nb
    var_b = np.maximum(q / nb - mean_b**2, 0.0) * nb / (nb - 1)  # unbiased sample variance
    return np.sqrt(var_b / nb) * nb  # of the sum over batches


def _rel_se(s: np.ndarray, q: np.ndarray, nb: int) -> float:
    """Median over lit pixels of the relative standard error of the summed image."""
    se = _batch_se(s, q, nb)
    lit = s > 0
    return float(np.median(se[lit] / s[lit])) if np.any(lit) else math.inf


def _normal_groups(xk: np.ndarray, sk: np.ndarray, n_med: float):
    """Distinct piece normals and, for each, the internal direction that refracts straight up to the camera.

    Returns grp (m-1,) int64, gux, guz, gfac (ng,) float64.
    """
    from labrig.sim import _mc_kernel as k

    dx = np.diff(xk)
    ds = np.diff(sk)
    ln = np.hypot(dx, ds)
    nrm = np.stack([ds / ln, -dx / ln], axis=1)  # outward normals (towards the air)
    keys: dict[tuple[float, float], int] = {}
    grp = np.empty(dx.size, dtype=np.int64)
    for j, (a, b) in enumerate(nrm):
        key = (round(float(a), 12), round(float(b), 12))
        grp[j] = keys.setdefault(key, len(keys))
    ng = len(keys)
    gux = np.empty(ng)
    guz = np.empty(ng)
    gfac = np.empty(ng)
    for (a, b), q in keys.items():
        # reverse path: a ray from the camera, direction d = (0, 0, 1), enters through normal (a, b)
        ci = -b  # cos of the air-side angle: d . (-n_out)
        r, ct = k.fresnel(1.0, n_med, ci)
        eta = 1.0 / n_med
        vx = eta * 0.0 + (eta * ci - ct) * a  # vector Snell's law, u' = eta d + (eta ci - ct) n_out
        vz = eta * 1.0 + (eta * ci - ct) * b
        nv = math.hypot(vx, vz)
        gux[q] = -vx / nv  # light travels the reverse way: towards the surface, then up
        guz[q] = -vz / nv
        # Fresnel transmittance (same both ways, Stokes) x dOmega_in / dOmega_out = cos_out / (n^2 cos_in)
        gfac[q] = (1.0 - r) * ci / (n_med * n_med * ct)
    return grp, gux, guz, gfac


def render_phantom(medium: Layer, geometry: CutGeometry, pixel_mm: float, shape: tuple[int, int],
                   photons: int, seed: int = 0, *, incidence_deg: float = 45.0, estimator: str = "nee",
                   cone_deg: float = 10.0, average_along_cuts: bool = True, target_error: float | None = None,
                   threads: int | None = None, batch_photons: int | None = None) -> PhantomImage:
    """Render a numerical phantom by Monte Carlo: collimated beam at ``incidence_deg``, camera at 0 degrees.

    Parameters
    ----------
    medium : the block's optical properties, a semi-infinite :class:`~labrig.sim.montecarlo.Layer`.
    geometry : the cuts (the same object for every medium of a series).
    pixel_mm : pixel size on the sample, mm.
    shape : (ny, nx) pixels; the field is nx * pixel_mm across the cuts, ny * pixel_mm along them.
    photons : photons launched over the field (rounded up to whole batches); the most launched when
        ``target_error`` is given.
    seed : master seed; the image depends on it and on ``batch_photons``, not on ``threads``.
    incidence_deg : beam angle from the vertical in the x-z plane (|angle| < 90; > 0 comes from -x).
    estimator : "nee" (next-event part plus analog tail, default), "cone" (analog within ``cone_deg``),
        or "both" (as "nee"); see the module notes.
    cone_deg : half-angle of the analog acceptance cone, degrees.
    average_along_cuts : the cuts, the beam and the camera are invariant along y, so the expected image is
        the same in every row; average the rows (each row then holds the mean over ny rows: ny times less
        variance for the same photons). False keeps the rows independent (a noisy 2-D image).
    target_error : stop, between rounds of batches, once the median relative standard error of the pixels
        is at most this (e.g. 0.02), or at ``photons``.

    Returns
    -------
    PhantomImage (``np.asarray(result)`` is ``result.image``, shape (ny, nx)).
    """
    from labrig.sim import _mc_kernel as k

    if not isinstance(medium, Layer):
        raise ConfigError("medium must be a labrig.sim.montecarlo.Layer.", source="medium")
    if math.isfinite(medium.thickness):
        raise ConfigError("the phantom block is semi-infinite; give the medium without a thickness.",
                          source="medium")
    if not isinstance(geometry, CutGeometry):
        raise ConfigError("geometry must be a CutGeometry (see wrinkle_cuts).", source="geometry")
    pix = _check_number(pixel_mm, "pixel_mm", lo=0.0, lo_open=True, fix="Give the pixel size in mm.")
    if (not isinstance(shape, (tuple, list))) or len(shape) != 2:
        raise ConfigError(f"shape must be (ny, nx), got {shape!r}.", source="shape")
    ny = check_int(shape[0], "shape", lo=1)
    nx = check_int(shape[1], "shape", lo=1)
    photons = check_int(photons, "photons", lo=1)
    seed = check_seed(seed)
    inc = _check_number(incidence_deg, "incidence_deg", lo=-89.0, hi=89.0,
                        fix="Give the beam angle from the vertical in degrees, |angle| <= 89.")
    if estimator not in ("nee", "cone", "both"):
        raise ConfigError(f"estimator must be 'nee', 'cone' or 'both', got {estimator!r}.", source="estimator")
    cone = _check_number(cone_deg, "cone_deg", lo=0.0, lo_open=True, hi=90.0, fix="Give a half-angle in degrees.")
    nthreads = resolve_threads(threads)
    bp = check_int(PHANTOM_BATCH_PHOTONS if batch_photons is None else batch_photons, "batch_photons", lo=1)
    target = None if target_error is None else _check_number(
        target_error, "target_error", lo=0.0, lo_open=True, hi=1.0, fix="Give a relative error such as 0.02.")

    lx, ly = nx * pix, ny * pix
    xk, sk = geometry.profile(lx)
    grp, gux, guz, gfac = _normal_groups(xk, sk, medium.n)
    bx, bz = math.sin(math.radians(inc)), math.cos(math.radians(inc))
    nb_total = max(1, -(-photons // bp))
    per = -(-photons // nb_total)
    use_nee = estimator in ("nee", "both")

    s_nee = np.zeros((ny, nx))  # next-event part
    s_tail = np.zeros((ny, nx))  # analog part for the paths next-event estimation leaves out
    s_cone = np.zeros((ny, nx))  # analog, every path
    s_est = np.zeros((ny, nx))  # the chosen estimator, and its sum of squares over batches
    q_est = np.zeros((ny, nx))
    scal_tot = np.zeros(4)
    seconds = 0.0
    done = 0
    while done < nb_total:
        nb = min(PHANTOM_ROUND_BATCHES, nb_total - done)
        seeds = batch_seeds(seed, done, nb)
        img_n = np.zeros((nb, ny, nx))
        img_c = np.zeros((nb, ny, nx))
        img_t = np.zeros((nb, ny, nx))
        scal = np.zeros((nb, 4))
        with _Threads(nthreads):
            t0 = time.perf_counter()
            k.run_phantom(seeds, np.int64(per), float(medium.mua), float(medium.mus), float(medium.g),
                          float(medium.n), xk, sk, lx, ly, pix, bx, bz, grp, gux, guz, gfac,
                          math.cos(math.radians(cone)), use_nee, img_n, img_c, img_t, scal)
            seconds += time.perf_counter() - t0
        if average_along_cuts:  # the scene is invariant along y: average the rows of each batch
            img_n, img_c, img_t = (np.broadcast_to(a.mean(axis=1, keepdims=True), a.shape)
                                   for a in (img_n, img_c, img_t))
        est = img_c if estimator == "cone" else img_n + img_t
        s_nee += img_n.sum(axis=0)
        s_tail += img_t.sum(axis=0)
        s_cone += img_c.sum(axis=0)
        s_est += est.sum(axis=0)
        q_est += (est**2).sum(axis=0)
        scal_tot += scal.sum(axis=0)
        done += nb
        if target is not None and done >= 2 and _rel_se(s_est, q_est, done) <= target:
            break
    n = done * per
    # radiance factor pi L / E: L = sum / (N * pixel area), E = 1 / (field area) per photon -> pi sum nx ny / N
    norm = math.pi * nx * ny
    nee_img = norm * s_nee / n
    tail_img = norm * s_tail / n
    cone_img = norm * s_cone / n
    img = norm * s_est / n
    se = norm * _batch_se(s_est, q_est, done) / n if done >= 2 else np.full_like(img, np.inf)
    if not (np.all(np.isfinite(img)) and np.all(np.isfinite(cone_img))):
        raise ConfigError("the rendering produced non-finite pixels; check the medium and geometry.",
                          source="medium")
    x_mm = (np.arange(nx) + 0.5) * pix
    return PhantomImage(image=img, se=se, cone=cone_img, nee=nee_img, tail=tail_img, pixel_mm=pix, x_mm=x_mm,
                        depth_mm=geometry.depth(x_mm, lx), specular=float(scal_tot[0] / n),
                        diffuse=float(scal_tot[1] / n), absorbed=float(scal_tot[2] / n), photons=int(n),
                        seconds=float(seconds), events_per_photon=float(scal_tot[3] / n))


def psf_of(medium: Layer, r_bins: Sequence[float] | np.ndarray, photons: int, seed: int = 0, *,
           beam_waist_mm: float = 0.0, threads: int | None = None) -> MCResult:
    """PSF of a medium: pencil beam at normal incidence on its flat surface, R(r) in 1/mm^2.

    Parameters
    ----------
    medium : the optical properties (semi-infinite; a finite ``thickness`` gives a slab, ambient n = 1).
    r_bins : (nr + 1,) increasing radial bin edges, mm.
    photons, seed, beam_waist_mm, threads : as for :func:`labrig.sim.montecarlo.simulate` (a finite
        ``beam_waist_mm`` gives the response to a Gaussian laser spot instead of a pencil beam).

    Returns
    -------
    MCResult with ``r_edges``, ``r_mid``, ``R_r`` (1/mm^2), ``R_r_se`` and the total ``Rd``.

    Notes
    -----
    This is the exitance per unit area (all exit directions) for normal incidence, the PSF the
    shift-invariant model assumes; the phantom images hold radiance towards a 0-degree camera under a
    45-degree beam. The difference between the two is part of what the phantom experiment measures.
    Use :func:`radial_transfer` to hand the result to the translucency tools.
    """
    if not isinstance(medium, Layer):
        raise ConfigError("medium must be a labrig.sim.montecarlo.Layer.", source="medium")
    return simulate(medium, photons=photons, seed=seed, r_edges=r_bins, beam_waist_mm=beam_waist_mm,
                    threads=threads)


def radial_transfer(r_edges: np.ndarray, R_r: np.ndarray, *, name: str = "mc_psf"):
    """Normalized transfer function H(f) (H(0) = 1) of a binned radial PSF, for the translucency tools.

    Parameters
    ----------
    r_edges : (nr + 1,) bin edges, mm.
    R_r : (nr,) reflectance per unit area in each annulus, 1/mm^2 (e.g. ``psf_of(...).R_r``).
    name : the transfer's name (part of the analysis cache key, with a hash of the profile).

    Returns
    -------
    labrig.analysis.deconvolution.RadialTransfer

    Notes
    -----
    Exact Hankel transform of the piecewise-constant profile: for a disc of radius r the 2-D Fourier
    transform of its indicator is r J1(2 pi f r) / f (Bracewell, The Fourier Transform and its
    Applications, "jinc"), so H(f) = sum_i R_i [r J1(2 pi f r) / f]_{r_i}^{r_i+1} / sum_i R_i pi (r_i+1^2 - r_i^2).
    Light beyond the last edge is left out (the profile is truncated there).
    """
    from scipy import special

    from labrig.analysis.deconvolution import RadialTransfer

    e = np.asarray(r_edges, dtype=np.float64)
    v = np.asarray(R_r, dtype=np.float64)
    if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0) or e[0] < 0 or not np.all(np.isfinite(e)):
        raise ConfigError("r_edges must be increasing finite radii >= 0 (mm).", source="r_edges")
    if v.shape != (e.size - 1,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ConfigError("R_r must have one finite, non-negative value per bin.", source="R_r")
    total = float(np.sum(v * np.pi * np.diff(e**2)))
    if total <= 0.0:
        raise ConfigError("R_r holds no light; run more photons or widen the bins.", source="R_r")

    def func(f: np.ndarray) -> np.ndarray:
        f = np.abs(np.asarray(f, dtype=np.float64))
        shape = f.shape
        ff = f.reshape(-1, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            disc = np.where(ff > 0, e * special.j1(2 * np.pi * ff * e) / np.where(ff > 0, ff, 1.0), np.pi * e**2)
        h = (np.diff(disc, axis=1) @ v) / total
        return h.reshape(shape)

    digest = hashlib.sha256(e.tobytes() + v.tobytes()).digest()
    key = (float(int.from_bytes(digest[:6], "big")),)  # a stable 48-bit fingerprint of the profile
    return RadialTransfer(name=name, params=key, func=func)
