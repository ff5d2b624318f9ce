"""Radial PSF profiles from a raw Bayer capture of a focused light spot.

Input is a linear float mosaic (counts per second after HDR merge, black and dark subtracted), its
per-pixel variance (same units squared) and a boolean ``valid`` mask (False for saturated pixels, glint
and defects). Nothing is demosaiced: each channel's profile uses only the samples of that channel.

Spot centre
-----------
:func:`spot_centre` is an iterated windowed centroid: with a window ``g`` symmetric about the current
estimate ``c``, the weighted centroid ``sum g(|p-c|) v(p) p / sum g v`` of a radially symmetric spot has
``c = c_true`` as its fixed point for any radial profile (dipole, Gaussian, ...), so the iteration is
unbiased where a Gaussian fit is not. Saturated pixels (``saturated`` mask) enter at the plateau value
(their clipped region is itself symmetric); other invalid pixels are dropped together with the pixel at
their mirror position so that the weighting stays symmetric.

Radial bins
-----------
Log-spaced annuli from ``r_min`` to ``r_max``. Per bin: the mean of the valid samples, the mean radius
of those samples (reported as the bin's radius) and their spread ``r_sd_mm`` (fits average the model over
it), and two standard errors:

* ``sigma_scatter``: the residual scatter about a straight line in r within the bin (the profile's own
  slope across a wide bin is not noise), divided by sqrt(n);
* ``sigma_noise``: from the noise model, sqrt(sum variance)/n.

* ``sigma_texture``: what a multiplicative spatial texture (skin's melanin, a flat field's error) puts into
  the bin mean. Pixel scatter over sqrt(n) treats the texture as independent per pixel; it is not: a pigment
  spot spans many pixels and several bins, so a bin mean averages far fewer independent texture values than
  pixels. The texture's relative autocovariance c(d) is estimated from the image itself: per pixel the
  relative residual u = (y - line fit of its bin) / bin mean, the masked, noise-weighted autocovariance of u
  by FFT (the noise model's variance taken off at lag 0), averaged over directions and cut at its first
  zero (the initial positive sequence, as for autocorrelation times: Geyer 1992, Stat. Sci. 7:473); the
  residuals here are about a quadratic in r and a first harmonic in angle per bin, so that a steep profile's
  curvature across a bin, smooth and radially symmetric, and the cos/sin(phi) a centre off by a fraction of a
  pixel leaves on every ring, are not taken for a texture (bins too small for them do not inform c). The
  relative covariance the texture adds to the bin means is then K_kl = sum c(x_i - x_j) / (n_k n_l) over
  pairs of distinct pixels i in k, j in l (a pixel's own variance is the scatter's; one FFT convolution per
  bin): ``texture_rel_cov``, and ``sigma_texture`` = value sqrt(K_kk). docs/physics.md section 15.

``sigma`` is the larger of the scatter and the noise model per bin: the noise model is the floor where few
pixels make the scatter itself noisy, the scatter wins where speckle, texture or flat-field error exceed
shot noise. It does not hold a correlated texture: ``sigma_with_texture`` = sqrt(sigma^2 +
sigma_texture^2) is each bin's own standard error with it (checked against the scatter over texture
realizations), and :meth:`RadialProfile.covariance` = diag(sigma^2) + value_k value_l K_kl the bins'
covariance. Neighbouring bins near the centre lie under the same pigment spots (correlation 0.9 and more),
so the per-bin error alone in a likelihood that takes the bins as independent weights the fit wrongly (the
skin fits of bench/psf_coverage.py covered the truth less often with it): a fit given a profile with
``texture_rel_cov`` takes the full covariance instead (``fit_psf(covariance="auto")``,
:mod:`labrig.analysis.psf_fit_problem`), as session fits of skin do (``fit_session(texture="auto")``).

Absolute units
--------------
A profile in counts/s per pixel becomes R(r) in 1/mm^2 per unit incident power with
:func:`to_reflectance`, given the count rate the incident beam gives on a perfect diffuse reflector
(:func:`incident_from_white` from a white-standard capture). Fits with a free amplitude
(:func:`labrig.analysis.psf_fit.fit_psf`, default) do not need this.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from labrig.analysis.bayer import channel_map, check_pattern
from labrig.analysis.psf_texture import TEXTURE_BIN_TERMS, texture_covariance
from labrig.errors import InputError

__all__ = ["RadialProfile", "spot_centre", "radial_profile", "radial_profiles", "to_reflectance",
           "incident_from_white", "excluded_core_radius", "texture_covariance"]

_CH = {"R": 0, "G": 1, "B": 2}


@dataclass(frozen=True, eq=False)
class RadialProfile:
    """One channel's radial profile.

    Attributes
    ----------
    r_mm : (m,) bin radii in mm (mean radius of the samples in the bin).
    value : (m,) mean intensity per bin (counts/s per pixel, or 1/mm^2 after :func:`to_reflectance`).
    sigma : (m,) standard error of ``value`` used by fits (the larger of the two below).
    n_pixels : (m,) valid samples per bin.
    channel : "R", "G" or "B" ("" if unknown).
    pixel_mm : pixel pitch on the sample in mm (None if unknown).
    centre_px : (x, y) spot centre in pixels (column, row; pixel centres at integers), None if unknown.
    excluded_radius_mm : radius around the centre left out (saturated core), mm.
    sigma_scatter, sigma_noise : (m,) the two error estimates (None where not available).
    units : "counts/s" or "1/mm^2".
    r_sd_mm : (m,) standard deviation of the sample radii in each bin (mm), or None. Fits use it to average
        the model over the bin (a bin mean of a curved profile is not its value at the mean radius).
    texture_rel_cov : (m, m) relative covariance of the bin values from a multiplicative spatial texture
        (Cov(value_k, value_l) / (value_k value_l)) beyond each pixel's own variance (which the scatter
        holds), or None where not estimated. Relative, so
        it does not change when the profile is rescaled (:func:`to_reflectance`).
    """

    r_mm: np.ndarray
    value: np.ndarray
    sigma: np.ndarray
    n_pixels: np.ndarray
    channel: str = ""
    pixel_mm: float | None = None
    centre_px: tuple[float, float] | None = None
    excluded_radius_mm: float = 0.0
    sigma_scatter: np.ndarray | None = None
    sigma_noise: np.ndarray | None = None
    units: str = "counts/s"
    r_sd_mm: np.ndarray | None = None
    texture_rel_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        m = np.asarray(self.r_mm).shape
        for name in ("value", "sigma", "n_pixels"):
            if np.asarray(getattr(self, name)).shape != m:
                raise InputError(f"RadialProfile.{name} must have the shape of r_mm {m}", name=name)
        if self.r_sd_mm is not None and np.asarray(self.r_sd_mm).shape != m:
            raise InputError(f"RadialProfile.r_sd_mm must have the shape of r_mm {m}", name="r_sd_mm")
        if self.texture_rel_cov is not None and np.asarray(self.texture_rel_cov).shape != m + m:
            raise InputError(f"RadialProfile.texture_rel_cov must be (m, m) with m = {m}", name="texture_rel_cov")

    @property
    def sigma_texture(self) -> np.ndarray | None:
        """(m,) what the texture adds to each bin value's standard error beyond the pixel scatter (same units
        as ``value``): value sqrt(K_kk) of ``texture_rel_cov``, or None."""
        if self.texture_rel_cov is None:
            return None
        return np.abs(self.value) * np.sqrt(np.maximum(np.diag(self.texture_rel_cov), 0.0))

    @property
    def sigma_with_texture(self) -> np.ndarray:
        """(m,) each bin value's standard error with the texture: sqrt(sigma^2 + sigma_texture^2)."""
        st = self.sigma_texture
        return np.asarray(self.sigma) if st is None else np.sqrt(np.asarray(self.sigma) ** 2 + st * st)

    def covariance(self) -> np.ndarray:
        """(m, m) covariance of the bin values: diag(sigma^2) + value_k value_l K_kl (``texture_rel_cov``), the
        texture's correlation across bins included; diag(sigma^2) without a texture estimate."""
        C = np.diag(np.asarray(self.sigma, dtype=float) ** 2)
        if self.texture_rel_cov is not None:
            v = np.asarray(self.value, dtype=float)
            C = C + np.outer(v, v) * self.texture_rel_cov
        return C

    def to_csv(self) -> str:
        """CSV text: '#' metadata lines, a header ``r_mm,intensity,sigma,n_pixels[,r_sd_mm]``, then rows."""
        out = io.StringIO()
        meta = {"channel": self.channel, "pixel_mm": self.pixel_mm, "units": self.units,
                "excluded_radius_mm": self.excluded_radius_mm,
                "centre_x_px": None if self.centre_px is None else self.centre_px[0],
                "centre_y_px": None if self.centre_px is None else self.centre_px[1]}
        for k, v in meta.items():
            if v is not None and v != "":
                out.write(f"# {k}={v!r}\n" if isinstance(v, float) else f"# {k}={v}\n")
        sd = self.r_sd_mm
        out.write("r_mm,intensity,sigma,n_pixels" + (",r_sd_mm\n" if sd is not None else "\n"))
        for i, (r, v, s, n) in enumerate(zip(self.r_mm, self.value, self.sigma, self.n_pixels, strict=True)):
            tail = f",{float(sd[i])!r}\n" if sd is not None else "\n"
            out.write(f"{float(r)!r},{float(v)!r},{float(s)!r},{int(n)}" + tail)
        return out.getvalue()

    @classmethod
    def from_csv(cls, text: str) -> RadialProfile:
        """Parse CSV text: optional '#' metadata, a header row naming r_mm, intensity, sigma (any order,
        extra columns ignored; n_pixels optional), then numeric rows.

        Raises
        ------
        InputError naming the line that does not parse.
        """
        meta: dict[str, str] = {}
        rows: list[list[str]] = []
        header: list[str] | None = None
        for lineno, raw in enumerate(str(text).splitlines(), start=1):
            line = raw.strip()
            if not line:
                continue
            if line.startswith("#"):
                key, sep, val = line[1:].partition("=")
                if sep:
                    meta[key.strip()] = val.strip()
                continue
            cells = [c.strip() for c in line.split(",")]
            if header is None:
                header = [c.lower() for c in cells]
                missing = [c for c in ("r_mm", "intensity", "sigma") if c not in header]
                if missing:
                    raise InputError(f"line {lineno}: header must name r_mm, intensity, sigma; missing "
                                     f"{missing} (got {cells})", name="csv")
                continue
            if len(cells) != len(header):
                raise InputError(f"line {lineno}: expected {len(header)} columns, got {len(cells)}", name="csv")
            rows.append(cells)
            try:
                [float(c) for c in cells]
            except ValueError:
                raise InputError(f"line {lineno}: not a number in {cells}", name="csv") from None
        if header is None or not rows:
            raise InputError("no header or no data rows; expected 'r_mm,intensity,sigma' then rows", name="csv")
        a = np.array(rows, dtype=float)
        col = {n: i for i, n in enumerate(header)}
        r, v, s = a[:, col["r_mm"]], a[:, col["intensity"]], a[:, col["sigma"]]
        if not (np.all(np.isfinite(a))):
            raise InputError("CSV holds NaN or Inf; drop those rows", name="csv")
        n = a[:, col["n_pixels"]].astype(int) if "n_pixels" in col else np.zeros(r.size, dtype=int)
        rsd = a[:, col["r_sd_mm"]] if "r_sd_mm" in col else None

        def fnum(key: str) -> float | None:
            if key not in meta or meta[key] in ("", "None"):
                return None
            try:
                return float(meta[key])
            except ValueError:
                raise InputError(f"metadata '# {key}={meta[key]}' is not a number", name="csv") from None

        cx, cy = fnum("centre_x_px"), fnum("centre_y_px")
        return cls(r_mm=r, value=v, sigma=s, n_pixels=n, channel=meta.get("channel", ""),
                   pixel_mm=fnum("pixel_mm"), centre_px=None if cx is None or cy is None else (cx, cy),
                   excluded_radius_mm=fnum("excluded_radius_mm") or 0.0, units=meta.get("units", "counts/s"),
                   r_sd_mm=rsd)


# ---------------------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------------------


def _check_image(image: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(image, dtype=float)
    if a.ndim != 2 or a.size == 0:
        raise InputError(f"expected a 2-D (H, W) array, got shape {a.shape}", name=name)
    return a


def _check_mask(mask: ArrayLike | None, shape: tuple[int, ...], name: str, default: bool) -> np.ndarray:
    if mask is None:
        return np.full(shape, default, dtype=bool)
    m = np.asarray(mask)
    if m.shape != shape:
        raise InputError(f"mask shape {m.shape} differs from the image {shape}", name=name)
    if m.dtype != bool:
        raise InputError(f"mask must be boolean, got {m.dtype}", name=name)
    return m


def _check_channel(channel: str) -> str:
    ch = str(channel).upper()
    if ch not in _CH:
        raise InputError(f"channel must be 'R', 'G' or 'B', got {channel!r}", name="channel")
    return ch


def _pixel(pixel_mm: float) -> float:
    try:
        p = float(pixel_mm)
    except (TypeError, ValueError):
        raise InputError(f"pixel_mm must be a number (mm per pixel), got {pixel_mm!r}", name="pixel_mm") from None
    if not (math.isfinite(p) and p > 0):
        raise InputError(f"pixel_mm must be > 0 mm, got {p}", name="pixel_mm")
    return p


# ---------------------------------------------------------------------------------------------------------
# spot centre
# ---------------------------------------------------------------------------------------------------------


def spot_centre(image: ArrayLike, valid: ArrayLike | None = None, *, pattern: str | None = None,
                channel: str | None = "G", saturated: ArrayLike | None = None,
                window_px: float | None = None, max_iter: int = 100, tol_px: float = 1e-4) -> tuple[float, float]:
    """Sub-pixel centre of a radially symmetric light spot.

    Parameters
    ----------
    image : (H, W) linear image or Bayer mosaic (counts/s), background near zero or uniform.
    valid : (H, W) bool, True where the value is usable; default all True.
    pattern : Bayer pattern ("RGGB", ...) when ``image`` is a mosaic; None for a single-channel image.
    channel : with ``pattern``, the channel whose samples are used ("G" has twice the samples);
        None uses every sample.
    saturated : (H, W) bool, pixels clipped at the top; they take the plateau value instead of being
        dropped. Default: none.
    window_px : standard deviation of the Gaussian window in pixels; default from the spot's size
        (2x the half-maximum radius, at least 3 px).
    max_iter, tol_px : iteration cap and convergence tolerance (pixels).

    Returns
    -------
    (x, y) : column and row of the centre in pixels (pixel centres at integer coordinates).
    """
    img = _check_image(image, "image")
    shape = img.shape
    ok = _check_mask(valid, shape, "valid", True)
    sat = _check_mask(saturated, shape, "saturated", False)
    use = np.ones(shape, dtype=bool)
    if pattern is not None and channel is not None:
        use = channel_map(check_pattern(pattern), shape) == _CH[_check_channel(channel)]
    good = ok & use & np.isfinite(img)
    if min(shape) < 2:
        raise InputError(f"image {shape} is too small to locate a spot in", name="image")
    if not np.any(good) and not np.any(sat & use):
        raise InputError("no valid pixels to locate the spot in", name="valid")
    vals = np.where(good, img, np.nan)
    bg = float(np.nanmedian(vals)) if np.any(good) else 0.0
    plateau = float(np.nanmax(vals)) if np.any(good) else 1.0
    v = np.where(sat & use, plateau, np.where(good, img, 0.0)) - bg
    v = np.clip(v, 0.0, None)
    weight_ok = (good | (sat & use))
    rows, cols = np.nonzero(use)
    vv = v[rows, cols]
    if vv.max() <= 0:
        raise InputError("the image has no spot above its background", name="image")
    # start: centroid of the samples above half maximum
    top = vv >= 0.5 * vv.max()
    x = float(np.average(cols[top], weights=vv[top]))
    y = float(np.average(rows[top], weights=vv[top]))
    if window_px is None:
        density = top.sum() / max(1, np.count_nonzero(use)) * use.size  # samples -> full-frame area
        r_half = math.sqrt(density / math.pi)
        window_px = max(3.0, 2.0 * r_half)
    w2 = 2.0 * float(window_px) ** 2
    good_f = (~(~(ok & np.isfinite(img)) & ~sat)).astype(float)  # 0 at invalid pixels of any channel
    h, wd = shape
    cols_f, rows_f = cols.astype(float), rows.astype(float)
    for _ in range(max_iter):
        # symmetric support: weight a sample by the validity at its mirror point about the current centre
        # (bilinear in the valid mask, so the excluded set is the exact mirror of the invalid one)
        my, mx = 2 * y - rows, 2 * x - cols
        inside = (my >= 0) & (my <= h - 1) & (mx >= 0) & (mx <= wd - 1)
        r0 = np.clip(np.floor(my).astype(int), 0, h - 2)
        c0 = np.clip(np.floor(mx).astype(int), 0, wd - 2)
        fy, fx = np.clip(my - r0, 0, 1), np.clip(mx - c0, 0, 1)
        mirror_ok = ((1 - fy) * (1 - fx) * good_f[r0, c0] + (1 - fy) * fx * good_f[r0, c0 + 1]
                     + fy * (1 - fx) * good_f[r0 + 1, c0] + fy * fx * good_f[r0 + 1, c0 + 1])
        keep = weight_ok[rows, cols] * inside * mirror_ok
        g = np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / w2) * vv * keep
        s = g.sum()
        if s <= 0:
            raise InputError("the spot vanished inside the centring window; check valid/saturated masks",
                             name="image")
        # einsum, not np.dot: a dot of this size (10^5 samples, every iteration) is threaded by OpenBLAS, whose
        # threads then spin-wait between calls (twice the CPU of a capture's profiles under two BLAS threads)
        nx, ny = float(np.einsum("i,i->", g, cols_f) / s), float(np.einsum("i,i->", g, rows_f) / s)
        done = math.hypot(nx - x, ny - y) < tol_px
        x, y = nx, ny
        if done:
            break
    return x, y


# ---------------------------------------------------------------------------------------------------------
# radial profile
# ---------------------------------------------------------------------------------------------------------


def excluded_core_radius(d_px: np.ndarray, ok: np.ndarray, *, min_valid: float = 0.75) -> float:
    """Radius (px) of the invalid core: the inner edge of the first 1-px ring whose valid fraction is at
    least ``min_valid``, scanning outwards from the centre. ``d_px`` (n,) sample distances, ``ok`` (n,)."""
    if d_px.size == 0:
        return 0.0
    ring = np.floor(d_px).astype(int)
    n_all = np.bincount(ring)
    n_ok = np.bincount(ring, weights=ok.astype(float), minlength=n_all.size)
    for k in range(n_all.size):
        if n_all[k] == 0:
            continue
        if n_ok[k] / n_all[k] >= min_valid:
            return float(k)
    return float(n_all.size)


def radial_profile(mosaic: ArrayLike, variance: ArrayLike | None, valid: ArrayLike | None, pattern: str,
                   channel: str, centre_px: tuple[float, float], pixel_mm: float, *,
                   r_min_mm: float | None = None, r_max_mm: float | None = None, n_bins: int = 40,
                   min_pixels: int = 8, core_radius_mm: float | None = None,
                   texture: bool = False) -> RadialProfile:
    """Radial profile of one colour channel straight from its Bayer samples.

    Parameters
    ----------
    mosaic : (H, W) linear mosaic in counts/s (black/dark subtracted, HDR merged).
    variance : (H, W) per-pixel variance of ``mosaic`` ((counts/s)^2), or None (scatter only).
    valid : (H, W) bool, False for saturated, glint or defective pixels; None = all valid.
    pattern : Bayer tile ("RGGB", "BGGR", "GRBG", "GBRG").
    channel : "R", "G" or "B".
    centre_px : (x, y) spot centre in pixels (e.g. from :func:`spot_centre`).
    pixel_mm : pixel pitch on the sample, mm.
    r_min_mm : inner edge of the first bin; default max(excluded core, 1 px).
    r_max_mm : outer edge of the last bin; default the distance to the nearest image edge (whole annuli).
    n_bins : number of log-spaced bins.
    min_pixels : bins with fewer valid samples are dropped (at least 3).
    core_radius_mm : force the excluded core radius; default from the invalid pixels around the centre.
    texture : estimate a multiplicative spatial texture's covariance of the bin means from the image
        (:func:`texture_covariance`; ``texture_rel_cov``, ``sigma_texture``, ``covariance()``); ``sigma`` is
        the same either way; a fit takes the covariance (``fit_psf(covariance="auto")``). Off by default: it
        costs about 0.15 s on a 320 x 240 frame, 1.5 s on 1280 x 960 (one FFT convolution per bin).

    Returns
    -------
    RadialProfile (counts/s per pixel).
    """
    img = _check_image(mosaic, "mosaic")
    shape = img.shape
    ok = _check_mask(valid, shape, "valid", True)
    var = None if variance is None else _check_image(variance, "variance")
    if var is not None and var.shape != shape:
        raise InputError(f"variance shape {var.shape} differs from mosaic {shape}", name="variance")
    ch = _check_channel(channel)
    p = _pixel(pixel_mm)
    try:
        cx, cy = (float(centre_px[0]), float(centre_px[1]))
    except (TypeError, ValueError, IndexError):
        raise InputError(f"centre_px must be (x, y) in pixels, got {centre_px!r}", name="centre_px") from None
    if not (math.isfinite(cx) and math.isfinite(cy) and -0.5 <= cx <= shape[1] - 0.5
            and -0.5 <= cy <= shape[0] - 0.5):
        raise InputError(f"centre {centre_px} lies outside the {shape[1]}x{shape[0]} image", name="centre_px")
    n_bins = int(n_bins)
    if n_bins < 1:
        raise InputError(f"n_bins must be >= 1, got {n_bins}", name="n_bins")
    min_pixels = max(3, int(min_pixels))
    use = channel_map(check_pattern(pattern), shape) == _CH[ch]
    ok = ok & np.isfinite(img)
    if var is not None:
        bad_var = ok & use & ~(np.isfinite(var) & (var >= 0))
        if np.any(bad_var):
            raise InputError(f"variance is negative or not finite at {int(bad_var.sum())} valid pixels",
                             name="variance")
    rows, cols = np.nonzero(use)
    d = np.hypot(cols - cx, rows - cy)
    good = ok[rows, cols]
    if core_radius_mm is None:
        core_px = excluded_core_radius(d, good)
    else:
        core_px = float(core_radius_mm) / p
        if not (math.isfinite(core_px) and core_px >= 0):
            raise InputError(f"core_radius_mm must be >= 0, got {core_radius_mm}", name="core_radius_mm")
    edge_px = min(cx + 0.5, shape[1] - 0.5 - cx, cy + 0.5, shape[0] - 0.5 - cy)
    r_lo = max(core_px, 1.0) * p if r_min_mm is None else float(r_min_mm)
    r_hi = edge_px * p if r_max_mm is None else float(r_max_mm)
    r_lo = max(r_lo, core_px * p)
    if not (math.isfinite(r_lo) and math.isfinite(r_hi) and 0 < r_lo < r_hi):
        raise InputError(f"empty radial range: r_min {r_lo:.4g} mm (excluded core {core_px * p:.4g} mm) must "
                         f"be below r_max {r_hi:.4g} mm; enlarge the frame or lower r_min_mm", name="r_min_mm")
    edges = np.geomspace(r_lo, r_hi, n_bins + 1)
    rmm = d * p
    sel = good & (rmm >= r_lo) & (rmm < r_hi)
    sel_rows, sel_cols = rows[sel], cols[sel]
    rs, vs = rmm[sel], img[sel_rows, sel_cols]
    vv = var[rows[sel], cols[sel]] if var is not None else None
    idx = np.searchsorted(edges, rs, side="right") - 1
    out_r, out_v, out_s, out_n, out_sc, out_no, out_sd = [], [], [], [], [], [], []
    tex_take: list[np.ndarray] = []  # per kept bin: its samples, relative residuals, relative noise
    tex_u: list[np.ndarray] = []
    tex_nz: list[np.ndarray] = []
    order = np.argsort(idx, kind="stable")
    idx_s = idx[order]
    starts = np.searchsorted(idx_s, np.arange(n_bins))
    stops = np.searchsorted(idx_s, np.arange(n_bins), side="right")
    for b in range(n_bins):
        take = order[starts[b]:stops[b]]
        n = take.size
        if n < min_pixels:
            continue
        rb, yb = rs[take], vs[take]
        rbar, ybar = float(rb.mean()), float(yb.mean())
        dr = rb - rbar
        # einsum, not np.dot: the outer bins' dots (10^4 samples) are threaded by OpenBLAS (see spot_centre)
        sxx = float(np.einsum("i,i->", dr, dr))
        slope = float(np.einsum("i,i->", dr, yb - ybar)) / sxx if sxx > 0 else 0.0
        res = yb - ybar - slope * dr
        dof = n - 2 if sxx > 0 else n - 1
        s_sc = math.sqrt(float(np.einsum("i,i->", res, res)) / max(dof, 1)) / math.sqrt(n)
        s_no = math.sqrt(float(vv[take].sum())) / n if vv is not None else float("nan")
        sig = s_sc if vv is None else max(s_sc, s_no)
        if texture and ybar != 0:
            # the texture's residuals are about a quadratic in r and a first harmonic in angle per bin: a steep
            # profile's curvature across a bin is smooth and radially symmetric, and a line would leave it to
            # look like a correlated texture; a spot centre off by a fraction of a pixel, or a diffuse centre
            # shifted from the entry point by the beam's oblique incidence, leaves cos/sin(phi) on every ring,
            # correlated around it (positive to lags of the ring's size, no error in the ring's mean): measured on
            # the simulated phantoms' red and blue spots before these terms, a 'texture' 60x the pixel scatter
            res_t = res
            if n > 2 * TEXTURE_BIN_TERMS:
                phi = np.arctan2(sel_rows[take] - cy, sel_cols[take] - cx)
                X = np.stack([np.ones(n), dr, dr * dr, np.cos(phi), np.sin(phi)], axis=1)
                coef, *_ = np.linalg.lstsq(X, yb, rcond=None)
                res_t = (yb - X @ coef) * math.sqrt(n / (n - TEXTURE_BIN_TERMS))
            tex_take.append(take)
            tex_u.append(res_t / ybar)
            # relative noise per pixel: the noise model's, else the bin's own pixel scatter (for the weights)
            nz_b = vv[take] / (ybar * ybar) if vv is not None else np.full(n, s_sc * s_sc * n / (ybar * ybar))
            # a bin too small for those terms still gets its texture term, but does not inform the estimate
            tex_nz.append(nz_b if n > 2 * TEXTURE_BIN_TERMS else np.full(n, np.inf))
        out_r.append(rbar)
        out_sd.append(math.sqrt(sxx / n))
        out_v.append(ybar)
        out_s.append(sig)
        out_n.append(n)
        out_sc.append(s_sc)
        out_no.append(s_no)
    if not out_r:
        raise InputError(f"no radial bin holds {min_pixels} valid {ch} samples; use fewer bins or check the "
                         f"valid mask", name="valid")
    s_arr = np.array(out_s)
    rel_cov = None
    if texture and len(tex_take) == len(out_r):
        tk = np.concatenate(tex_take)
        bins = np.concatenate([np.full(t.size, k) for k, t in enumerate(tex_take)])
        rel_cov, _ = texture_covariance(sel_rows[tk], sel_cols[tk], np.concatenate(tex_u),
                                        np.concatenate(tex_nz), bins, len(out_r), noise_model=var is not None)
        # sigma (what fits with independent bins weight by) is left as it was: with the texture's per-bin
        # error in it but its correlation across bins not, the skin fits of bench/psf_coverage.py covered the
        # truth less often, not more (docs/physics.md section 15); a likelihood with the full covariance
        # (RadialProfile.covariance) holds it
    if np.any(s_arr <= 0):
        # a perfectly flat bin without a noise model: floor at the smallest positive error so that fits can
        # weight it (reported, not hidden: sigma_scatter keeps the zero)
        pos = s_arr[s_arr > 0]
        if pos.size == 0:
            raise InputError("every bin has zero scatter and no variance was given; pass the variance image",
                             name="variance")
        s_arr = np.where(s_arr > 0, s_arr, pos.min())
    return RadialProfile(
        r_mm=np.array(out_r), value=np.array(out_v), sigma=s_arr, n_pixels=np.array(out_n, dtype=int),
        channel=ch, pixel_mm=p, centre_px=(cx, cy), excluded_radius_mm=core_px * p,
        sigma_scatter=np.array(out_sc), sigma_noise=None if var is None else np.array(out_no),
        r_sd_mm=np.array(out_sd), texture_rel_cov=rel_cov)


def radial_profiles(mosaic: ArrayLike, variance: ArrayLike | None, valid: ArrayLike | None, pattern: str,
                    pixel_mm: float, *, centre_px: tuple[float, float] | None = None,
                    saturated: ArrayLike | None = None, **kwargs) -> dict[str, RadialProfile]:
    """Profiles of R, G and B around one shared centre (from the green samples unless given).

    ``kwargs`` go to :func:`radial_profile`. Returns {"R": ..., "G": ..., "B": ...}.
    """
    if centre_px is None:
        sat = None if saturated is None else np.asarray(saturated, dtype=bool)
        centre_px = spot_centre(mosaic, valid, pattern=pattern, channel="G", saturated=sat)
    return {ch: radial_profile(mosaic, variance, valid, pattern, ch, centre_px, pixel_mm, **kwargs)
            for ch in "RGB"}


def incident_from_white(white: ArrayLike, valid: ArrayLike | None, pattern: str, channel: str, *,
                        reflectance: float = 0.99) -> float:
    """Count rate (counts/s) the incident beam would give on a perfect diffuse reflector, one channel.

    ``white`` is a capture of the same beam on a diffuse white standard of ``reflectance`` (linear
    counts/s, background subtracted, the whole spot in frame and unsaturated). Each channel samples a
    fraction f of the pixels (1/4 for R and B, 1/2 for G), so the plane integral of that channel's image
    is sum(samples)/f; divided by the standard's reflectance it is the incident rate.
    """
    img = _check_image(white, "white")
    ok = _check_mask(valid, img.shape, "valid", True)
    ch = _check_channel(channel)
    rho = float(reflectance)
    if not (0 < rho <= 1):
        raise InputError(f"reflectance must be in (0, 1], got {reflectance}", name="reflectance")
    use = channel_map(check_pattern(pattern), img.shape) == _CH[ch]
    if np.any(use & ~ok):
        raise InputError(f"{int((use & ~ok).sum())} {ch} pixels of the white capture are invalid (saturated?); "
                         "take it with a shorter exposure", name="valid")
    vals = img[use]
    if not np.all(np.isfinite(vals)):
        raise InputError("white capture holds NaN or Inf", name="white")
    frac = use.mean()
    total = float(vals.sum()) / frac / rho
    if total <= 0:
        raise InputError("white capture has no signal above background", name="white")
    return total


def to_reflectance(profile: RadialProfile, incident_counts_per_s: float) -> RadialProfile:
    """Profile in counts/s per pixel -> R(r) in 1/mm^2 per unit incident power.

    R = value / (incident * pixel_mm^2): the plane integral of R, sum(value)/incident over the pixels,
    is then the fraction of the incident power reflected.
    """
    if profile.units != "counts/s":
        raise InputError(f"profile is already in {profile.units}", name="profile")
    if profile.pixel_mm is None:
        raise InputError("profile has no pixel_mm; set it before converting", name="profile")
    inc = float(incident_counts_per_s)
    if not (math.isfinite(inc) and inc > 0):
        raise InputError(f"incident count rate must be > 0, got {incident_counts_per_s}", name="incident")
    k = 1.0 / (inc * profile.pixel_mm**2)
    return replace(profile, value=profile.value * k, sigma=profile.sigma * k,
                   sigma_scatter=None if profile.sigma_scatter is None else profile.sigma_scatter * k,
                   sigma_noise=None if profile.sigma_noise is None else profile.sigma_noise * k,
                   units="1/mm^2")
