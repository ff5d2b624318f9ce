"""Render what the simulated camera sees: sample, light, analyzer and laser spot, through the sensor.

Forward model (per colour band c, sample-plane position x; units in :mod:`labrig.sim.config`):

1. Irradiance. The lamp (direction l, ``light.incidence_deg`` from the normal) gives
   E(x) = E_c * max(n(x) . l, 0) * lit(x) on a surface with normal n from the height map; ``lit`` is 0 where
   a cut shadows the point (ray march towards the lamp over the cut relief).
2. Diffuse (subsurface) light, depolarized. Light enters with the P-polarized Fresnel transmittance
   T_p(theta_i) (Fresnel equations, Hecht, *Optics*, 4th ed., §4.6) and leaves as radiant exitance
   M_c = Rd_c * (PSF_c ** (T_p E)) (shift-invariant model, Jensen et al. 2001 §2, with the pencil-beam
   response R_c(r) = Rd_c PSF_c(r) of :mod:`labrig.analysis.psf_models`). By default R_c is exact transport:
   the ``mc`` model of the sample's (mua, musp, g, n) on the "world" Monte Carlo tables, as the camera sees it
   (crossed analyzer, normal view); :func:`set_transport` (or ``render.transport``) selects the dipole
   (docs/physics.md §14). The convolution is done with a
   type-II DCT, which is exact circular convolution of the half-sample-symmetric extension of the image
   (Martucci, IEEE Trans. Signal Process. 42:1038, 1994), so edges reflect instead of wrapping.
   Skin: hemoglobin transmittance exp(-c_H b_H,c) multiplies the light before the blur (dermis), melanin
   exp(-c_M b_M,c) after it (epidermis). White: M_c = rho_c E (Lambertian, no blur). Dark: nothing.
3. Specular light keeps the illumination's polarization: a Torrance-Sparrow microfacet lobe with a Beckmann
   distribution and the Cook-Torrance shadowing term (Cook & Torrance, ACM TOG 1(1):7, 1982, §4),
   Fresnel reflectance for p-polarized light. Its Lambertian-equivalent exitance is
   S = pi * L_s = pi F_p D G E_perp / (4 n . v) (camera along v = +z).
4. Analyzer at theta from parallel, extinction eps: I = D/2 + S [(1 - eps) cos^2 theta + eps].
5. Laser spot (the lamp follows ``World.set_illumination``; ``light.off_while_laser`` interlocks it): P
   photons/s of a Gaussian beam of 1/e^2 radius w give exitance P T_p R(|x - x0|) with R the sample's
   absolute PSF of that line (the same model as the blur in 2) convolved with the beam (``beam_waist_mm = w``), seen
   through the line's channel QE, plus a specular glint of the beam itself (Gaussian, polarized).
6. Camera: pixel photon rate = exitance * ``optics.exitance_to_pixel_mm2()`` (camera equation), then the
   sensor (:mod:`labrig.sim.sensor`).

Only what a frame needs is computed: the specular term is skipped where even its largest possible value
times the analyzer's transmission is below ``render.skip_floor_sigma`` of the noise floor; the laser spot
is evaluated only inside the radius where it exceeds that floor. The blur keeps only the DCT frequencies
where the sample's transfer exceeds ``TRANSFER_FLOOR`` (1e-10 of H(0); the dipole's H falls like
exp(-2 pi f z_r), so this is a small block of the grid; exact transport's sharper core keeps more of it), normals are computed only where the surface
tilts (flat phantoms: the window around the cuts), and the specular lobe is evaluated in float32.
:func:`reference_scene` is the plain float64 evaluation without these shortcuts; the photon rates agree
with it to ~1e-5 of the local mean (tests/sim_world/test_render_fast.py, bench/render.py). Irradiance,
shading and its spectrum (shared by samples with one surface and index), PSF transfers, diffuse and
specular images and laser-profile tables are cached in ``world.cache`` keyed by the configuration parts
they depend on.

Frames are seeded: frame ``i`` draws from ``SeedSequence([config.seed, i])``, so config + metadata
regenerate it exactly (:func:`regenerate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.fft
from scipy import special

from labrig.analysis.bayer import tile as bayer_tile
from labrig.analysis.psf_models import PSFModel, get_model
from labrig.errors import ConfigError
from labrig.sim.config import LaserLineConfig, SampleConfig, WorldConfig
from labrig.sim.samples import height_map, pigment_maps, pixel_grid
from labrig.sim.sensor import Sensor

if TYPE_CHECKING:
    from labrig.sim.world import World

__all__ = [
    "render_frame",
    "expected_frame",
    "photon_rate",
    "regenerate",
    "frame_rng",
    "fresnel_rp",
    "beckmann",
    "malus",
    "snapshot",
    "Scene",
    "blur",
    "dct_transfer",
    "ground_truth",
    "GroundTruth",
    "reference_scene",
    "transport",
    "set_transport",
    "TRANSPORTS",
]

_WORKERS = 2  # FFT threads (the machine this runs on is small)


# ----------------------------------------------------------------------------------------------------------
# small physics functions
# ----------------------------------------------------------------------------------------------------------
def fresnel_rp(cos_i: np.ndarray | float, n: float) -> np.ndarray:
    """Fresnel power reflectance for p-polarized light from air into index ``n``.

    r_p = (n cos_i - cos_t) / (n cos_i + cos_t) with sin_t = sin_i / n (Fresnel equations, Hecht,
    *Optics*, §4.6; sign convention irrelevant for |r_p|^2). Zero at Brewster's angle atan(n); ((n-1)/(n+1))^2 at normal
    incidence.

    Parameters
    ----------
    cos_i : array, cosine of the angle of incidence, in [0, 1].
    n : refractive index of the sample (ambient 1).
    """
    a = np.asarray(cos_i)
    c = np.clip(a if a.dtype == np.float32 else a.astype(np.float64), 0.0, 1.0)  # float32 stays float32
    if c.ndim == 0:
        sin_t2 = (1.0 - c * c) / (n * n)
        cos_t = np.sqrt(1.0 - sin_t2)
        rp = (n * c - cos_t) / (n * c + cos_t)
        return rp * rp
    # the same operations in place (frames: four arrays instead of eleven)
    cos_t = np.multiply(c, c)
    np.subtract(1.0, cos_t, out=cos_t)
    cos_t /= n * n  # sin^2 theta_t
    np.subtract(1.0, cos_t, out=cos_t)
    np.sqrt(cos_t, out=cos_t)
    c *= n
    den = c + cos_t
    c -= cos_t
    c /= den
    c *= c
    return c


def beckmann(cos_h: np.ndarray, m: float) -> np.ndarray:
    """Beckmann microfacet distribution D(h) = exp(-tan^2 a / m^2) / (pi m^2 cos^4 a), per steradian.

    Normalized so that the projected facet area is one: int D cos a dw = 1 (Beckmann distribution as in
    Walter et al., EGSR 2007, "Microfacet models for refraction", §5.1; tested numerically).
    float32 input is computed in float32.
    """
    a = np.asarray(cos_h)
    c = np.clip(a if a.dtype == np.float32 else a.astype(np.float64), 1e-6, 1.0)
    c2 = c * c
    tan2 = (1.0 - c2) / c2
    return np.exp(tan2 * (-1.0 / (m * m))) / (np.pi * m * m * c2 * c2)


def malus(theta_deg: float, extinction: float) -> float:
    """Analyzer transmission of the polarized (specular) part: (1 - eps) cos^2 theta + eps."""
    c = math.cos(math.radians(theta_deg))
    return (1.0 - extinction) * c * c + extinction


def frame_rng(seed: int, frame_index: int) -> np.random.Generator:
    """The generator of frame ``frame_index``: ``default_rng(SeedSequence([seed, frame_index]))``."""
    if frame_index < 0:
        raise ConfigError(f"frame_index must be >= 0, got {frame_index!r}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(frame_index)]))


def _normalize(v: tuple[float, float, float]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


# ----------------------------------------------------------------------------------------------------------
# cached scene parts
# ----------------------------------------------------------------------------------------------------------
@dataclass
class _Geometry:
    """Surface geometry of a sample under the lamp.

    The normals are held over ``window`` only: outside it the surface is flat (normal +z) and lit, so
    ``cos_i`` is the lamp's l_z there. A curved surface (dome, undulation) has the whole frame as window.
    """

    cos_i: np.ndarray  # (H, W) float32, n . l clipped at 0, times the lit mask
    window: tuple[slice, slice]  # rows, columns of the frame that the normals below cover
    nx: np.ndarray  # window-sized float32, surface normal components
    ny: np.ndarray
    nz: np.ndarray
    nz_min: float  # smallest n . v among lit pixels (bounds the specular term)


def _nbytes(value: Any) -> int:
    """Bytes of the arrays a cache entry holds: an array, a tuple or list of entries, or an object's array
    attributes (the geometry, the sensor's response and dark maps, a spot's radial table)."""
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(_nbytes(v) for v in value)
    attrs = getattr(value, "__dict__", None)
    if attrs:
        return sum(int(v.nbytes) for v in attrs.values() if isinstance(v, np.ndarray))
    return 0


def _cached(world: World, key: tuple[Any, ...], make: Any) -> Any:
    """``world.cache[key]``, made by ``make()`` on a miss; least recently used entries are evicted once the
    arrays held exceed ``render.cache_mb`` (eviction only costs time: entries are recomputed identically)."""
    cache = world.cache
    with world.lock:
        if key in cache:
            val = cache.pop(key)
            cache[key] = val  # most recently used last
            return val
    val = make()
    budget = world.config.render.cache_mb * 2**20
    with world.lock:
        cache[key] = val
        total = sum(_nbytes(v) for v in cache.values())
        for old in list(cache):
            if total <= budget:
                break
            size = _nbytes(cache[old])
            if old != key and size:
                del cache[old]
                total -= size
    return val


def _shadow_lit(cuts: np.ndarray, light_dir: np.ndarray, pixel_mm: float) -> np.ndarray:
    """1 where the lamp sees the point over the cut relief, 0 in cast shadow (float32, (H, W)).

    Ray march towards the lamp one pixel at a time: the point at horizontal distance s is shadowed if the
    relief there rises above the ray, h(x + s u) > h(x) + s / tan(theta) (u the lamp's azimuth). Only
    points inside cuts (h < 0) can be shadowed (the relief never rises above the flat surface), so only
    they are marched; outside the frame the surface is flat (h = 0).
    """
    lx, ly, lz = (float(v) for v in light_dir)
    horiz = math.hypot(lx, ly)
    lit = np.ones(cuts.shape, dtype=np.float32)
    ii, jj = np.nonzero(cuts < 0)
    if ii.size == 0 or horiz < 1e-9:
        return lit
    depth = float(-cuts.min())
    rise_per_mm = lz / horiz  # 1 / tan(theta)
    n_steps = int(math.ceil(depth / rise_per_mm / pixel_mm)) + 1
    ux, uy = lx / horiz, ly / horiz
    pad = n_steps + 1
    padded = np.pad(cuts, pad)
    w_pad = padded.shape[1]
    flat_padded = padded.ravel()
    # deepest points first: after step k only the points with h(x) + s_k / tan(theta) < 0 can still be
    # shadowed (the ray is above the relief, which is <= 0, for the others), a prefix of this order
    here = cuts[ii, jj]
    order = np.argsort(here)
    ii, jj, here = ii[order], jj[order], here[order]
    at = (ii + pad) * w_pad + (jj + pad)
    ok = np.ones(ii.size, dtype=bool)
    for k in range(1, n_steps + 1):
        dj = int(round(k * ux))
        di = int(round(k * uy))
        if dj == 0 and di == 0:
            continue
        rise = np.float32(math.hypot(dj, di) * pixel_mm * rise_per_mm)
        m = int(np.searchsorted(here, -rise, side="left"))  # here < -rise <=> here + rise < 0
        if m == 0:
            break  # the ray only climbs from here on
        ok[:m] &= np.take(flat_padded, at[:m] + (di * w_pad + dj)) <= here[:m] + rise
    lit[ii, jj] = ok
    return lit


def _relief_window(cuts: np.ndarray) -> tuple[slice, slice]:
    """Rows and columns holding every nonzero pixel of ``cuts`` with a margin of 2 pixels (clipped to the
    frame): outside them the surface is flat, and so are the one-sided differences np.gradient takes at
    the window's edges (they see only zeros there, as the central differences of the whole frame do)."""
    h, w = cuts.shape
    nonzero = cuts != 0
    rows = np.flatnonzero(nonzero.any(axis=1))
    if rows.size == 0:
        return slice(0, 0), slice(0, 0)
    cols = np.flatnonzero(nonzero.any(axis=0))
    return (slice(max(int(rows[0]) - 2, 0), min(int(rows[-1]) + 3, h)),
            slice(max(int(cols[0]) - 2, 0), min(int(cols[-1]) + 3, w)))


def _geometry_key(world: World, sample: SampleConfig) -> tuple[Any, ...]:
    cfg = world.config
    return ("geometry", sample.surface, cfg.light.direction(), cfg.optics.pixel_mm, cfg.sensor.shape)


def _geometry(world: World, sample: SampleConfig) -> _Geometry:
    """Normals, lamp incidence and shadows of the sample's surface (shared by samples with one surface)."""
    cfg = world.config

    def make() -> _Geometry:
        p = cfg.optics.pixel_mm
        shape = cfg.sensor.shape
        surf = sample.surface
        base, cuts = height_map(surf, shape, p)
        lv = _normalize(cfg.light.direction()).astype(np.float32)
        cut_win = _relief_window(cuts)
        if surf.dome_mm[2] > 0 or surf.undulation_mm > 0:  # curved base: normals everywhere
            win: tuple[slice, slice] = (slice(0, shape[0]), slice(0, shape[1]))
            height = base + cuts
        else:  # flat base (height_map returns zeros): only the cuts tilt the surface
            win = cut_win
            height = cuts
        hw = height[win]
        whole = hw.size == height.size
        if not whole:  # flat pixels: n = +z, n . l = l_z (and lit: the cuts never rise above the surface)
            cos_i = np.full(shape, lv[2], dtype=np.float32)
        if hw.size == 0:
            empty = np.zeros((0, 0), dtype=np.float32)
            return _Geometry(cos_i, win, empty, empty, empty, 1.0)
        gy, gx = np.gradient(hw, np.float32(p))
        nz = np.multiply(gx, gx)
        tmp = np.multiply(gy, gy)
        nz += tmp
        nz += np.float32(1.0)
        np.sqrt(nz, out=nz)
        np.divide(np.float32(1.0), nz, out=nz)
        nx = np.multiply(np.negative(gx, out=gx), nz, out=gx)
        ny = np.multiply(np.negative(gy, out=gy), nz, out=gy)
        ci = np.multiply(nx, lv[0])
        ci += np.multiply(ny, lv[1], out=tmp)
        ci += np.multiply(nz, lv[2], out=tmp)
        np.maximum(ci, 0.0, out=ci)  # = clip at 0 (no NaN here)
        if whole:
            cos_i = ci
        else:
            cos_i[win] = ci
        if cuts[cut_win].size:  # cuts are 0 outside their window, as outside the frame
            cos_i[cut_win] *= _shadow_lit(cuts[cut_win], lv, p)
        nz_min = float(np.min(nz, where=cos_i[win] > 0, initial=1.0))  # 1: flat pixels, or none lit
        return _Geometry(cos_i, win, nx, ny, nz, nz_min)

    return _cached(world, _geometry_key(world, sample), make)


def _shading(world: World, sample: SampleConfig) -> np.ndarray:
    """Irradiance factor entering the sample, T_p(theta_i) cos(theta_i) * lit, (H, W) float32 (cached;
    shared by samples with one surface and index)."""

    def make() -> np.ndarray:
        geo = _geometry(world, sample)
        out = np.empty_like(geo.cos_i)
        if geo.nx.size < out.size:  # outside the window every pixel has the flat value
            lz = np.full(1, _normalize(world.config.light.direction()).astype(np.float32)[2])
            out.fill(((1.0 - fresnel_rp(lz, sample.n)).astype(np.float32) * lz)[0])
        ci = geo.cos_i[geo.window]
        t = fresnel_rp(ci, sample.n)
        np.subtract(1.0, t, out=t)
        t *= ci
        out[geo.window] = t
        return out

    return _cached(world, ("shading", _geometry_key(world, sample), sample.n), make)


def _model(world: World, name: str, n: float, waist_mm: float) -> PSFModel:
    if name in ("dipole", "multipole"):
        settings: dict[str, Any] = {"n": n, "beam_waist_mm": waist_mm}
    else:
        settings = {"beam_waist_mm": waist_mm}
    return _cached(world, ("psf_model", name, n, waist_mm), lambda: get_model(name, **settings))


#: How the world renders a sample's subsurface light: "exact" (Monte Carlo transport, the default) or
#: "dipole" (the diffusion dipole, as before issue 15).
TRANSPORTS = ("exact", "dipole")


def transport(world: World) -> str:
    """The world's subsurface transport: what :func:`set_transport` chose for this world, else its
    configuration's ``render.transport`` ("exact" by default)."""
    kind = getattr(world, "transport", None) or getattr(world.config.render, "transport", None) or "exact"
    if kind not in TRANSPORTS:
        raise ConfigError(f"render transport must be one of {TRANSPORTS}, got {kind!r}")
    return str(kind)


def set_transport(world: World, kind: str) -> None:
    """Render ``world`` with exact transport ("exact", the default) or the diffusion dipole ("dipole").

    Overrides the configuration's ``render.transport`` for this world object; clears the render cache
    (everything downstream of the PSF changes)."""
    if kind not in TRANSPORTS:
        raise ConfigError(f"transport must be one of {TRANSPORTS}, got {kind!r}")
    with world.lock:
        world.transport = kind  # type: ignore[attr-defined]
        world.cache.clear()


def _exact(world: World, sample: SampleConfig) -> bool:
    """Whether the sample's subsurface PSF is rendered by exact transport: the world asks for it and the
    sample's PSF is the physical one of its (mua, musp, g, n) (psf_model "dipole" without psf_theta:
    the default), not an explicitly given shape model."""
    return sample.psf_model == "dipole" and sample.psf_theta is None and transport(world) == "exact"


def _sample_model(world: World, sample: SampleConfig, waist_mm: float) -> PSFModel:
    """The model the sample's subsurface light is rendered with (pencil beam for waist 0).

    Exact transport: the ``mc`` model (analysis/psf_mc.py) on the "world" tables (Monte Carlo runs
    independent of the "fit" tables that fits use), in the camera's detection (crossed analyzer, normal
    view: docs/physics.md, "The camera's view of the spot"), for the sample's g and n."""
    if not _exact(world, sample):
        return _model(world, sample.psf_model, sample.n, waist_mm)

    def make() -> PSFModel:
        from labrig.errors import InputError

        try:
            return get_model("mc", g=sample.g, n=sample.n, detection="camera", table="world",
                             beam_waist_mm=waist_mm)
        except InputError as err:
            raise ConfigError(f"samples[{sample.id}]: {err}; or render this world with the dipole "
                              "(render.transport = 'dipole', labrig.sim.render.set_transport)") from None

    return _cached(world, ("psf_model", "mc", sample.g, sample.n, waist_mm), make)


def _transport_key(world: World, sample: SampleConfig) -> tuple[Any, ...]:
    return ("exact", sample.g) if _exact(world, sample) else (sample.psf_model,)


_N_TAB = 8192  # radial frequencies of the transfer table (geometric), see dct_transfer
_DIRECT_TRANSFER_PX = 65536  # grids up to this size evaluate H directly (no table, no band limit)
#: Transfer values below this fraction of H(0) are dropped (the band limit of the subsurface blur).
TRANSFER_FLOOR = 1e-10


def _dct_freqs(shape: tuple[int, int], pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (1/mm) of the DCT-II grid along rows and columns: k / (2 N pixel_mm)."""
    h, w = shape
    return np.arange(h) / (2.0 * h * pixel_mm), np.arange(w) / (2.0 * w * pixel_mm)


def _table_freqs(shape: tuple[int, int], pixel_mm: float) -> tuple[np.ndarray, float, float]:
    """The geometric radial table of the grid: f_tab (n_tab + 1,) with f_tab[0] = 0 and f0 e^(k dl) after,
    reaching just beyond the grid's largest frequency; and f0, dl."""
    h, w = shape
    fy, fx = _dct_freqs(shape, pixel_mm)
    f_pos = [float(v) for v in (fy[1] if h > 1 else 0.0, fx[1] if w > 1 else 0.0) if v > 0]
    f0 = min(f_pos) / 16.0
    dl = math.log(math.hypot(fy[-1], fx[-1]) * 1.001 / f0) / (_N_TAB - 1)
    return np.concatenate([[0.0], f0 * np.exp(dl * np.arange(_N_TAB))]), f0, dl


def _dct_grid(shape: tuple[int, int], pixel_mm: float,
              block: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where the DCT-II grid frequencies (of the top-left ``block`` of the grid) fall in the table of
    :func:`_table_freqs`: f lies between f_tab[index] and f_tab[index + 1], at the fraction ``weight`` of
    the way in log f. Returns index (intp) and weight (float32)."""
    fy, fx = _dct_freqs(shape, pixel_mm)
    if block is not None:
        fy, fx = fy[:block[0]], fx[:block[1]]
    _, f0, dl = _table_freqs(shape, pixel_mm)
    # table position u = 1 + log(f / f0) / dl = 1 + log(f^2 / f0^2) / (2 dl), in float32 (the interpolation
    # is accurate to ~1e-6 anyway); only f = 0 (k = 0, 0) lies below f0: it gets u = 0, the f = 0 entry
    u = np.add.outer((fy * fy).astype(np.float32), (fx * fx).astype(np.float32))
    u[0, 0] = f0 * f0
    u *= np.float32(1.0 / (f0 * f0))
    np.log(u, out=u)
    u *= np.float32(0.5 / dl)
    u += np.float32(1.0)
    u[0, 0] = 0.0
    index = u.astype(np.intp)
    np.minimum(index, _N_TAB - 1, out=index)
    u -= index  # exact in float32 (u < 2^13)
    return index, u


def _transfer_tables(model: PSFModel, theta: Any, f_tab: np.ndarray) -> np.ndarray:
    """H at the table frequencies and its steps to the next entry, (c, 2, n_tab + 1) float32."""
    rows = np.atleast_2d(model.transfer(f_tab, np.asarray(theta, dtype=float))).astype(np.float32)
    return np.stack([np.stack([row, np.diff(row, append=row[-1:])]) for row in rows])


def _fill_transfer(out: np.ndarray, table: np.ndarray, index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``out`` = H on the grid by linear interpolation in log f: row[i] + step[i] * weight (float32)."""
    # np.take: ~10x faster than fancy indexing for a small table; mode="clip" skips buffering ``out``
    np.take(table[0], index, out=out, mode="clip")
    step = np.take(table[1], index, mode="clip")
    step *= weight
    out += step
    return out


def _band_limit(f_tab: np.ndarray, row: np.ndarray, n: int, pixel_mm: float) -> int:
    """Number of DCT-II frequencies k < K (of N = ``n``) to keep: beyond K every frequency lies above the
    last table frequency where |H| > TRANSFER_FLOOR * H(0)."""
    above = np.flatnonzero(np.abs(row) > TRANSFER_FLOOR * abs(float(row[0])))
    if above.size == 0:
        return 1
    j = int(above[-1]) + 1
    if j >= f_tab.size:
        return n
    return min(n, int(math.ceil(f_tab[j] * 2.0 * n * pixel_mm)) + 1)  # f = k / (2 N p)


def _sample_transfer(world: World, sample: SampleConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sample's transfer per band on the DCT-II grid, each only over the top-left block (K_y, K_x) of
    frequencies where |H| exceeds ``TRANSFER_FLOOR`` (all of the grid on small frames); float32, cached."""
    cfg = world.config
    shape = cfg.sensor.shape
    p = cfg.optics.pixel_mm
    key = ("transfer", _transport_key(world, sample), sample.n, sample.theta(), shape, p)

    def make() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        model = _sample_model(world, sample, 0.0)
        if shape[0] * shape[1] <= _DIRECT_TRANSFER_PX:
            full = dct_transfer(model, np.asarray(sample.theta()), shape, p)
            return full[0], full[1], full[2]
        f_tab, _, _ = _table_freqs(shape, p)
        blocks = []
        for table in _transfer_tables(model, sample.theta(), f_tab):
            block = (_band_limit(f_tab, table[0], shape[0], p), _band_limit(f_tab, table[0], shape[1], p))
            index, weight = _dct_grid(shape, p, block)
            blocks.append(_fill_transfer(np.empty(block, dtype=np.float32), table, index, weight))
        return blocks[0], blocks[1], blocks[2]

    return _cached(world, key, make)


def _dct_lowpass(image: np.ndarray, block: tuple[int, int]) -> np.ndarray:
    """The top-left ``block`` of dctn(image, type 2, ortho): rows first (all of them), then the columns
    that are kept. Exact (the DCT is separable)."""
    k1, k2 = block
    if (k1, k2) == image.shape:
        return scipy.fft.dctn(image, type=2, norm="ortho", workers=_WORKERS)
    part = scipy.fft.dct(image, type=2, norm="ortho", axis=1, workers=_WORKERS)[:, :k2]
    return scipy.fft.dct(part, type=2, norm="ortho", axis=0, workers=_WORKERS, overwrite_x=True)[:k1]


def _idct_lowpass(spec: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """idctn (type 2, ortho) onto ``shape`` of a spectrum that is zero outside its top-left block ``spec``:
    columns first (only those that are nonzero), then every row. Exact."""
    k1, k2 = spec.shape
    if (k1, k2) == shape:
        return scipy.fft.idctn(spec, type=2, norm="ortho", workers=_WORKERS, overwrite_x=True)
    cols = np.zeros((shape[0], k2), dtype=spec.dtype)
    cols[:k1] = spec
    cols = scipy.fft.idct(cols, type=2, norm="ortho", axis=0, workers=_WORKERS, overwrite_x=True)
    full = np.zeros(shape, dtype=spec.dtype)
    full[:, :k2] = cols
    return scipy.fft.idct(full, type=2, norm="ortho", axis=1, workers=_WORKERS, overwrite_x=True)


def blur(image: np.ndarray, transfer_dct: np.ndarray) -> np.ndarray:
    """Convolve ``image`` (H, W) with a radial PSF given by its transfer on the DCT-II grid (H, W).

    Symmetric convolution (Martucci 1994): idct2(dct2(x) * H(k / 2N)) is the circular convolution of the
    half-sample-symmetric extension of x with the PSF periodized over (2H, 2W): edges reflect, no wrap.
    Use :func:`dct_transfer` for ``transfer_dct``.
    """
    spec = scipy.fft.dctn(image, type=2, norm="ortho", workers=_WORKERS)
    spec *= transfer_dct
    return scipy.fft.idctn(spec, type=2, norm="ortho", workers=_WORKERS, overwrite_x=True)


def dct_transfer(model: PSFModel, theta: Any, shape: tuple[int, int], pixel_mm: float) -> np.ndarray:
    """Transfer H of ``model`` on the DCT-II grid f = (k_y / 2H, k_x / 2W) / pixel_mm, float32.

    Equal to ``transfer_grid(model, theta, (2H, 2W), pixel_mm)[:H, :W]`` (to 1e-6 on large grids, where H,
    radial and smooth, is interpolated linearly in log f from a geometric table of 8192 radial
    frequencies).

    Parameters
    ----------
    model : PSFModel
    theta : (k,) or (c, k) parameters
    shape : (H, W)
    pixel_mm : float

    Returns
    -------
    (H, W) or (c, H, W) float32
    """
    h, w = shape
    th = np.asarray(theta, dtype=float)
    if h * w <= _DIRECT_TRANSFER_PX:
        fy, fx = _dct_freqs(shape, pixel_mm)
        return model.transfer(np.hypot(fy[:, None], fx[None, :]), th).astype(np.float32)
    index, weight = _dct_grid(shape, pixel_mm)
    tables = _transfer_tables(model, th, _table_freqs(shape, pixel_mm)[0])
    out = np.empty((tables.shape[0], h, w), dtype=np.float32)
    for c, table in enumerate(tables):
        _fill_transfer(out[c], table, index, weight)
    return out if th.ndim > 1 else out[0]


def _pigments(world: World, sample: SampleConfig) -> tuple[np.ndarray, np.ndarray]:
    cfg = world.config
    assert sample.skin is not None
    key = ("pigments", sample.id, sample.skin, cfg.seed, cfg.sensor.shape, cfg.optics.pixel_mm)
    return _cached(world, key, lambda: pigment_maps(sample.skin, cfg.sensor.shape, cfg.optics.pixel_mm,
                                                    seed=cfg.seed, sample_id=sample.id))


def _shading_spectrum(world: World, sample: SampleConfig) -> np.ndarray:
    """dctn (type 2, ortho) of :func:`_shading`, float32 (cached, and shared by the samples with the same
    surface and index: one forward transform for all their bands). Always the whole transform, which each
    sample slices: a block computed for one sample's band limit would differ from another's in round-off,
    and frames must not depend on which samples the cache has seen."""
    return _cached(world, ("shading_dct", _geometry_key(world, sample), sample.n),
                   lambda: scipy.fft.dctn(_shading(world, sample), type=2, norm="ortho", workers=_WORKERS))


def _sites(pattern: str | None, c: int) -> list[tuple[slice, slice]]:
    """The parts of the frame that hold band ``c``: the whole frame (``pattern`` None), or the strided
    Bayer sites of colour ``c`` in ``pattern``."""
    if pattern is None:
        return [(slice(None), slice(None))]
    tl = bayer_tile(pattern)
    return [(slice(dy, None, 2), slice(dx, None, 2)) for dy in (0, 1) for dx in (0, 1) if tl[dy, dx] == c]


def _diffuse_exitance(world: World, sample: SampleConfig, *, mosaic: str | None = None) -> np.ndarray:
    """Radiant exitance of the diffuse (depolarized) light per band, photons s^-1 mm^-2, (3, H, W) float32;
    with ``mosaic`` (a Bayer pattern) only its (H, W) mosaic: each pixel the band of its colour.

    The blur keeps, per band, only the block of DCT frequencies where |H| > ``TRANSFER_FLOOR`` (the dipole's
    H falls like exp(-2 pi f z_r)): orthonormality bounds the error of the dropped rest by
    2 sqrt(H W) TRANSFER_FLOOR rms(input), ~4e-7 of the mean for a 2048 x 1536 frame (tested against the
    full transform).
    """
    cfg = world.config
    bands = cfg.light.band_irradiance()
    shape = cfg.sensor.shape
    out = np.empty(shape if mosaic else (3,) + shape, dtype=np.float32)

    def target(c: int, site: tuple[slice, slice]) -> np.ndarray:
        return out[site] if mosaic else out[c]

    if sample.kind == "dark":
        out[...] = 0.0
        return out
    geo = _geometry(world, sample)
    if sample.kind == "white":
        for c, (r, e) in enumerate(zip(sample.reflectance, bands, strict=True)):
            for site in _sites(mosaic, c):
                np.multiply(geo.cos_i[site], np.float32(r * e), out=target(c, site))
        return out
    model = _sample_model(world, sample, 0.0)
    rd = np.asarray(model.total(np.asarray(sample.theta())), dtype=np.float64)
    transfer = _sample_transfer(world, sample)
    skin = sample.skin if sample.kind == "skin" else None
    if skin is not None:
        c_m, c_h = _pigments(world, sample)
        trans = _shading(world, sample)
        e_in = np.empty(shape, dtype=np.float32)
    else:  # one forward transform for all bands
        spec = _shading_spectrum(world, sample)
    keep = np.float32(1.0 - sample.polarized_fraction)  # the rest leaves polarized (_shallow_exitance)
    for c in range(3):
        hc = transfer[c]
        if skin is not None:
            # hemoglobin (dermis) before the blur, melanin (epidermis) after it
            np.multiply(c_h, np.float32(-skin.b_hemoglobin[c]), out=e_in)
            np.exp(e_in, out=e_in)
            e_in *= trans
            prod = _dct_lowpass(e_in, hc.shape)
        else:
            prod = spec[:hc.shape[0], :hc.shape[1]].copy()
        prod *= hc
        blurred = _idct_lowpass(prod, shape)
        for site in _sites(mosaic, c):
            target(c, site)[...] = blurred[site]
        if not mosaic:
            _epidermis_and_gain(out[c], c_m if skin is not None else None,
                                np.float32(-skin.b_melanin[c]) if skin is not None else None,
                                np.float32(rd[c] * bands[c]), keep)
    if mosaic:  # one contiguous pass over the mosaic, with per-pixel factors (strided ones are slow)
        _epidermis_and_gain(out, c_m if skin is not None else None,
                            _bayer_rows([-skin.b_melanin[c] for c in range(3)], mosaic, shape[1])
                            if skin is not None else None,
                            _bayer_rows([rd[c] * bands[c] for c in range(3)], mosaic, shape[1]), keep)
    return out


def _bayer_rows(values: Any, pattern: str, width: int) -> np.ndarray:
    """(1, 2, W) float32: ``values[c]`` at each pixel of colour c in the two rows of a ``pattern`` tile;
    multiplies an (H, W) image viewed as (H/2, 2, W) (:func:`_pairs`) without a frame-sized map."""
    tl = bayer_tile(pattern)
    rows = np.empty((1, 2, width), dtype=np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            rows[0, dy, dx::2] = np.float32(values[tl[dy, dx]])  # rounded to float32 as the scalar would be
    return rows


def _pairs(a: np.ndarray) -> np.ndarray:
    """View an (H, W) array (H even) as (H/2, 2, W): row pairs, to broadcast :func:`_bayer_rows` over."""
    if not a.flags.c_contiguous:  # reshape would copy, and writes through the view must reach ``a``
        raise ValueError("_pairs needs a C-contiguous array")
    return a.reshape(a.shape[0] // 2, 2, a.shape[1])


def _epidermis_and_gain(dst: np.ndarray, c_m: np.ndarray | None, minus_b_m: Any, gain: Any,
                        keep: np.float32) -> None:
    """In place: dst *= exp(-c_M b_M) (skin), *= Rd E (``gain``), clipped at 0, *= 1 - polarized fraction.

    ``minus_b_m`` and ``gain`` are float32 scalars (``dst`` one band) or :func:`_bayer_rows` (``dst`` a
    mosaic)."""
    mosaic = np.ndim(gain) == 3
    view = _pairs(dst) if mosaic else dst
    if c_m is not None:
        t = np.multiply(_pairs(c_m) if mosaic else c_m, minus_b_m)
        np.exp(t, out=t)
        view *= t
    view *= gain
    np.clip(dst, 0.0, None, out=dst)  # FFT round-off can leave -1e-9 where the light is zero
    if keep != 1:
        dst *= keep


def _shallow_exitance(world: World, sample: SampleConfig) -> np.ndarray | None:
    """Subsurface light that keeps its polarization (short-path limit: unblurred), (3, H, W) float32.

    f Rd_c T_p E_c (times the epidermal melanin transmittance for skin), f = ``polarized_fraction``; the
    depolarized diffuse light is scaled by 1 - f, so the total subsurface light is unchanged.
    """
    f = sample.polarized_fraction
    if f <= 0 or not sample.subsurface:
        return None
    cfg = world.config
    model = _sample_model(world, sample, 0.0)
    rd = np.asarray(model.total(np.asarray(sample.theta())), dtype=np.float64)
    trans = _shading(world, sample)
    bands = cfg.light.band_irradiance()
    out = np.stack([trans * np.float32(f * rd[c] * bands[c]) for c in range(3)])
    if sample.kind == "skin":
        assert sample.skin is not None
        c_m, _ = _pigments(world, sample)
        for c in range(3):
            out[c] *= np.exp(-c_m * np.float32(sample.skin.b_melanin[c]))
    return out


def _has_polarized(sample: SampleConfig) -> bool:
    """Whether any light from this sample keeps its polarization (surface reflection or shallow paths)."""
    surface = sample.specular and sample.kind not in ("white", "dark")
    return surface or (sample.polarized_fraction > 0 and sample.subsurface)


def _specular_factor(world: World, sample: SampleConfig) -> np.ndarray:
    """S / E_perp: Lambertian-equivalent specular exitance per unit beam irradiance, (H, W) float32 (cached,
    shared by samples with one surface and index: do not modify).

    Evaluated in float32 (relative error ~1e-6, tested against a float64 evaluation), over the geometry's
    window only: flat pixels outside it share one value.
    """
    return _cached(world, ("specular_factor", _geometry_key(world, sample), sample.n),
                   lambda: _make_specular_factor(world, sample))


def _make_specular_factor(world: World, sample: SampleConfig) -> np.ndarray:
    cfg = world.config
    geo = _geometry(world, sample)
    lv = _normalize(cfg.light.direction())
    hv = _normalize((lv[0], lv[1], lv[2] + 1.0))  # half vector of l and v = +z
    cos_d = float(lv @ hv)  # angle between l and h: the same for every pixel
    f_p = float(fresnel_rp(cos_d, sample.n))
    m = sample.surface.roughness
    h0, h1, h2 = (np.float32(v) for v in hv)
    g_scale = np.float32(2.0 / hv[2])  # 2 / (v . h)
    k = np.float32(math.pi * f_p / 4.0)

    def lobe(nx: np.ndarray, ny: np.ndarray, nz: np.ndarray, n_l: np.ndarray) -> np.ndarray:
        """pi F_p D(n.h) G / (4 n.v), float32; ``n_l`` = n . l (only where it is > 0 does the value count)."""
        n_h = nx * h0
        if h1 != 0:
            n_h += ny * h1
        n_h += nz * h2
        # Cook-Torrance G = min(1, 2 (n.h)(n.v)/(v.h), 2 (n.h)(n.l)/(v.h)), clipped at 0 (n.h < 0: no light)
        g = np.minimum(nz, n_l)
        g *= n_h
        g *= g_scale
        np.clip(g, 0.0, 1.0, out=g)
        s = _beckmann32(n_h, m)
        s *= g
        s /= nz
        s *= k
        return s

    s = np.empty(geo.cos_i.shape, dtype=np.float32)
    if geo.nx.size < s.size:  # flat pixels (normal = +z) share one value
        one = np.ones(1, dtype=np.float32)
        s.fill(lobe(one * 0, one * 0, one, one * np.float32(lv[2]))[0])
    ci = geo.cos_i[geo.window]
    if ci.size:
        sw = lobe(geo.nx, geo.ny, geo.nz, ci)
        sw *= ci > 0  # no light, no reflection (attached and cast shadows)
        s[geo.window] = sw
    return s


def _beckmann32(cos_h: np.ndarray, m: float) -> np.ndarray:
    """:func:`beckmann` for float32 input, in place on a new array: exp(-tan^2 a / m^2) / (pi m^2 cos^4 a)."""
    c2 = np.clip(cos_h, np.float32(1e-6), np.float32(1.0))
    c2 *= c2
    d = np.reciprocal(c2)  # 1 / cos^2 = 1 + tan^2
    c2 *= c2
    c2 *= np.float32(math.pi * m * m)  # pi m^2 cos^4
    d -= np.float32(1.0)
    d *= np.float32(-1.0 / (m * m))
    np.exp(d, out=d)
    d /= c2
    return d


def _specular_bound(world: World, sample: SampleConfig) -> float:
    """Upper bound of S / E_perp over the frame: pi F_p D_max / (4 nz_min), D_max = 1/(pi m^2), G <= 1
    (plus f max Rd for shallow polarized subsurface light)."""
    bound = 0.0
    if sample.polarized_fraction > 0 and sample.subsurface:  # shallow light: f Rd T_p cos <= f max Rd
        model = _sample_model(world, sample, 0.0)
        bound += sample.polarized_fraction * float(np.max(model.total(np.asarray(sample.theta()))))
    if not sample.specular or sample.kind in ("dark", "white"):
        return bound
    cfg = world.config
    geo = _geometry(world, sample)
    lv = _normalize(cfg.light.direction())
    hv = _normalize((lv[0], lv[1], lv[2] + 1.0))
    f_p = float(fresnel_rp(float(lv @ hv), sample.n))
    m = sample.surface.roughness
    return bound + math.pi * f_p / (math.pi * m * m) / (4.0 * geo.nz_min)


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample a (3, H, W) image at the Bayer sites of ``pattern``: (H, W) float32 (strided copies)."""
    tl = bayer_tile(pattern)
    out = np.empty(rgb.shape[1:], dtype=np.float32)
    for dy in (0, 1):
        for dx in (0, 1):
            out[dy::2, dx::2] = rgb[tl[dy, dx], dy::2, dx::2]
    return out


class Scene:
    """Cached per-sample mosaics of the lamp-lit scene (photon rates at the pixels, photons/s)."""

    @staticmethod
    def sensor(world: World) -> Sensor:
        cfg = world.config
        return _cached(world, ("sensor", cfg.sensor, cfg.seed), lambda: Sensor(cfg.sensor, seed=cfg.seed))

    @staticmethod
    def diffuse(world: World, sample: SampleConfig) -> np.ndarray:
        """Diffuse photon rate at each pixel (its own band), before the analyzer; (H, W) float32."""
        cfg = world.config
        key = ("diffuse_mosaic", sample, cfg.light, cfg.optics, cfg.sensor.shape, cfg.sensor.bayer, cfg.seed)

        def make() -> np.ndarray:
            out = _diffuse_exitance(world, sample, mosaic=cfg.sensor.bayer)
            out *= np.float32(cfg.optics.exitance_to_pixel_mm2())
            return out

        return _cached(world, key, make)

    @staticmethod
    def specular(world: World, sample: SampleConfig) -> np.ndarray:
        """Polarized photon rate at each pixel (surface reflection plus shallow subsurface light), before the
        analyzer; (H, W) float32."""
        cfg = world.config
        key = ("specular_mosaic", sample, cfg.light, cfg.optics, cfg.sensor.shape, cfg.sensor.bayer)

        def make() -> np.ndarray:
            kappa = cfg.optics.exitance_to_pixel_mm2()
            if sample.specular and sample.kind not in ("white", "dark"):
                rows = _bayer_rows([e * kappa for e in cfg.light.band_irradiance()], cfg.sensor.bayer,
                                   cfg.sensor.shape[1])
                spec = np.multiply(_pairs(_specular_factor(world, sample)), rows).reshape(cfg.sensor.shape)
            else:
                spec = np.zeros(cfg.sensor.shape, dtype=np.float32)
            shallow = _shallow_exitance(world, sample)
            if shallow is not None:
                spec += _mosaic(shallow, cfg.sensor.bayer) * np.float32(kappa)
            return spec

        return _cached(world, key, make)


@dataclass(frozen=True)
class GroundTruth:
    """What the simulated world holds for one sample, for tests of protocols and analysis.

    Attributes
    ----------
    sample : SampleConfig
    diffuse_exitance : (3, H, W) float32
        Diffuse (depolarized) radiant exitance per band under the lamp, photons s^-1 mm^-2.
    diffuse_rate, specular_rate : (H, W) float32
        Photon rate at each pixel (its own band) of the depolarized and the polarized light before the
        analyzer; a frame at analyzer angle theta sees diffuse_rate/2 + specular_rate [(1 - eps) cos^2 theta
        + eps]. specular_rate includes shallow_rate.
    shallow_rate : (H, W) float32
        The part of specular_rate that is shallow subsurface light (``polarized_fraction``; zero when 0).
    shading : (H, W) float32
        Irradiance factor of the geometry: cos(incidence) * lit * T_p(incidence) (white: without T_p).
    melanin, hemoglobin : (H, W) float32 or None
        Pigment density maps (skin only).
    psf_model : PSFModel or None
        The model the subsurface PSF is rendered with (pencil beam); None for white and dark.
    theta : (3, k) float64 or None
        Its parameters per band.
    total_reflectance : (3,) float64 or None
        Plane integral of the PSF per band (Rd).
    """

    sample: SampleConfig
    diffuse_exitance: np.ndarray
    diffuse_rate: np.ndarray
    specular_rate: np.ndarray
    shallow_rate: np.ndarray
    shading: np.ndarray
    melanin: np.ndarray | None
    hemoglobin: np.ndarray | None
    psf_model: PSFModel | None
    theta: np.ndarray | None
    total_reflectance: np.ndarray | None


def ground_truth(world: World, sample_id: str) -> GroundTruth:
    """The rendered truth of ``sample_id`` in ``world`` (arrays are the render cache's: do not modify)."""
    cfg = world.config
    sample = cfg.sample(sample_id)
    geo = _geometry(world, sample)
    model = theta = rd = None
    shading = geo.cos_i
    if sample.subsurface:
        model = _sample_model(world, sample, 0.0)
        theta = np.asarray(sample.theta(), dtype=np.float64)
        rd = np.asarray(model.total(theta), dtype=np.float64)
        shading = _shading(world, sample)
    c_m = c_h = None
    if sample.kind == "skin":
        c_m, c_h = _pigments(world, sample)
    spec = Scene.specular(world, sample) if _has_polarized(sample) \
        else np.zeros(cfg.sensor.shape, dtype=np.float32)
    shallow = _shallow_exitance(world, sample)
    shallow_rate = np.zeros(cfg.sensor.shape, dtype=np.float32) if shallow is None else \
        _mosaic(shallow, cfg.sensor.bayer) * np.float32(cfg.optics.exitance_to_pixel_mm2())
    return GroundTruth(sample, _diffuse_exitance(world, sample), Scene.diffuse(world, sample), spec,
                       shallow_rate, shading, c_m, c_h, model, theta, rd)


def reference_scene(world: World, sample_id: str) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Scene.diffuse` and :meth:`Scene.specular` of ``sample_id`` by the plain evaluation the fast
    path replaces, in float64: normals over the whole frame, the transfer on the whole DCT grid
    (:func:`dct_transfer`) and full transforms (no band limit), the specular lobe at every pixel.

    Slow (several times a cold frame); tests and ``bench/render.py`` check the renderer against it.
    Shadows are the same discrete ray march (:func:`_shadow_lit`) on the whole frame.

    Returns
    -------
    diffuse_rate, specular_rate : (H, W) float64, photons/s per pixel in its band, before the analyzer.
    """
    cfg = world.config
    sample = cfg.sample(sample_id)
    p, shape = cfg.optics.pixel_mm, cfg.sensor.shape
    bands = cfg.light.band_irradiance()
    kappa = cfg.optics.exitance_to_pixel_mm2()
    base, cuts = height_map(sample.surface, shape, p)
    gy, gx = np.gradient((base + cuts).astype(np.float64), p)
    nz = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
    nx, ny = -gx * nz, -gy * nz
    lv = _normalize(cfg.light.direction())
    cos_i = np.clip(nx * lv[0] + ny * lv[1] + nz * lv[2], 0.0, None)
    cos_i *= _shadow_lit(cuts, lv.astype(np.float32), p)
    c_m = c_h = None
    if sample.kind == "skin":
        assert sample.skin is not None
        c_m, c_h = (a.astype(np.float64) for a in pigment_maps(sample.skin, shape, p, seed=cfg.seed,
                                                                 sample_id=sample.id))
    diffuse = np.zeros((3,) + shape)
    specular = np.zeros((3,) + shape)
    if sample.kind == "white":
        diffuse = np.stack([r * e * cos_i for r, e in zip(sample.reflectance, bands, strict=True)])
    elif sample.subsurface:
        model = _sample_model(world, sample, 0.0)
        theta = np.asarray(sample.theta(), dtype=np.float64)
        rd = np.asarray(model.total(theta), dtype=np.float64)
        hdct = dct_transfer(model, theta, shape, p).astype(np.float64)
        shading = (1.0 - fresnel_rp(cos_i, sample.n)) * cos_i
        f = sample.polarized_fraction
        skin = sample.skin
        for c in range(3):
            e_in = shading if c_h is None or skin is None else shading * np.exp(-c_h * skin.b_hemoglobin[c])
            out = scipy.fft.idctn(scipy.fft.dctn(e_in, type=2, norm="ortho") * hdct[c], type=2, norm="ortho")
            epidermis = 1.0 if c_m is None or skin is None else np.exp(-c_m * skin.b_melanin[c])
            diffuse[c] = np.clip(out * epidermis * rd[c] * bands[c], 0.0, None) * (1.0 - f)
            if f > 0:
                specular[c] = f * rd[c] * bands[c] * shading * epidermis  # shallow, unblurred
    if sample.specular and sample.kind not in ("white", "dark"):
        hv = _normalize((lv[0], lv[1], lv[2] + 1.0))
        f_p = float(fresnel_rp(float(lv @ hv), sample.n))
        n_h = nx * hv[0] + ny * hv[1] + nz * hv[2]
        n_l = nx * lv[0] + ny * lv[1] + nz * lv[2]
        g = np.clip(np.minimum(2 * n_h * nz / hv[2], 2 * n_h * n_l / hv[2]), 0.0, 1.0)
        lobe = np.pi * f_p * beckmann(n_h, sample.surface.roughness) * g / (4.0 * nz) * (cos_i > 0)
        specular += np.stack([lobe * e for e in bands])
    tl = bayer_tile(cfg.sensor.bayer)
    rates = []
    for rgb in (diffuse, specular):
        mosaic = np.empty(shape)
        for dy in (0, 1):
            for dx in (0, 1):
                mosaic[dy::2, dx::2] = rgb[tl[dy, dx], dy::2, dx::2] * kappa
        rates.append(mosaic)
    return rates[0], rates[1]


# ----------------------------------------------------------------------------------------------------------
# laser spot
# ----------------------------------------------------------------------------------------------------------
class _RadialTable:
    """A radial profile R(r) tabulated on a linear grid (to ``r0 = 12`` pixels, step r0/192) joined to a
    geometric one (1500 steps to ``r_lim``); lookups interpolate log R linearly, with the table index
    computed arithmetically (no search)."""

    N_LIN = 192
    N_GEO = 1500

    def __init__(self, pixel_mm: float, r_lim_mm: float, profile: Any) -> None:
        self.r0 = 12.0 * pixel_mm
        self.dr = self.r0 / self.N_LIN
        r_lim = max(r_lim_mm, 1.1 * self.r0)
        self.log_q = math.log(r_lim / self.r0) / self.N_GEO
        self.r = np.concatenate([np.arange(self.N_LIN) * self.dr,
                                 self.r0 * np.exp(self.log_q * np.arange(self.N_GEO + 1))])
        self.R = np.asarray(profile(self.r), dtype=np.float64)
        self.logR = np.log(np.maximum(self.R, 1e-300)).astype(np.float32)
        self.slope = np.diff(self.logR, append=self.logR[-1:])

    def __call__(self, r: np.ndarray) -> np.ndarray:
        r = np.asarray(r, dtype=np.float32)
        u = np.log(np.maximum(r, np.float32(self.r0)) * np.float32(1.0 / self.r0))
        u *= np.float32(1.0 / self.log_q)
        u += np.float32(self.N_LIN)
        lin = r < self.r0
        u[lin] = r[lin] * np.float32(1.0 / self.dr)
        np.clip(u, 0.0, np.float32(self.r.size - 1.001), out=u)
        i = u.astype(np.intp)
        val = np.take(self.logR, i)
        val += np.take(self.slope, i) * (u - i)
        return np.exp(val)


def _spot_table(world: World, sample: SampleConfig, line: LaserLineConfig, r_lim_mm: float) -> _RadialTable:
    """The exitance per incident photon R(r) (1/mm^2) of the line's spot on the sample, tabulated."""
    p = world.config.optics.pixel_mm
    key = ("spot_table", sample.kind, _transport_key(world, sample), sample.n, sample.theta(), sample.reflectance,
           line.waist_mm, line.psf_channel, line.incidence_deg, p, round(r_lim_mm, 6))

    def make() -> _RadialTable:
        if sample.kind == "white":
            w = max(line.waist_mm, 1e-6)
            rho = sample.reflectance[line.psf_channel]
            return _RadialTable(p, r_lim_mm,
                                lambda r: rho * 2.0 / (np.pi * w * w) * np.exp(-2 * r * r / (w * w)))
        model = _sample_model(world, sample, line.waist_mm)
        t_in = 1.0 - float(fresnel_rp(math.cos(math.radians(line.incidence_deg)), sample.n))
        th = np.asarray(sample.theta()[line.psf_channel])
        return _RadialTable(p, r_lim_mm, lambda r: t_in * model.profile(r, th))

    return _cached(world, key, make)


def _pixel_profile(table: _RadialTable, dx: np.ndarray, dy: np.ndarray, pixel_mm: float) -> np.ndarray:
    """Pixel-averaged R around the spot: k x k midpoint subsamples near the centre, centre value far out.

    dx, dy are offsets (mm) of the pixel centres from the spot centre, broadcastable to (h, w).
    """
    r = np.hypot(dx, dy).astype(np.float32)
    out = table(r)
    for r_in, k in ((16 * pixel_mm, 3), (4 * pixel_mm, 7)):
        sel = r < r_in
        if not np.any(sel):
            continue
        off = ((np.arange(k) + 0.5) / k - 0.5) * pixel_mm
        ddx = np.broadcast_to(dx, r.shape)[sel][:, None, None] + off[None, :, None]
        ddy = np.broadcast_to(dy, r.shape)[sel][:, None, None] + off[None, None, :]
        out[sel] = table(np.hypot(ddx, ddy)).mean(axis=(1, 2))
    return out


def _gauss_pixel(dx: np.ndarray, dy: np.ndarray, waist_mm: float, pixel_mm: float) -> np.ndarray:
    """Pixel integral / pixel area of a unit-power Gaussian beam 2/(pi w^2) exp(-2 r^2/w^2), 1/mm^2.

    Separable: per axis the 1-D Gaussian of sigma w/2 integrates to (erf(b) - erf(a))/2 over the pixel.
    """
    s = max(waist_mm, 1e-6) / 2.0 * math.sqrt(2.0)
    h = pixel_mm / 2.0
    fx = 0.5 * (special.erf((dx + h) / s) - special.erf((dx - h) / s))
    fy = 0.5 * (special.erf((dy + h) / s) - special.erf((dy - h) / s))
    return fx * fy / (pixel_mm * pixel_mm)


def _band_map(world: World, line: LaserLineConfig) -> np.ndarray:
    """Band-equivalent photons per photon of ``line`` at each pixel: channel_qe / qe of its channel."""
    cfg = world.config

    def make() -> np.ndarray:
        band_eq = np.asarray(line.channel_qe, dtype=np.float64) / np.asarray(cfg.sensor.qe, dtype=np.float64)
        tl = bayer_tile(cfg.sensor.bayer)
        out = np.empty(cfg.sensor.shape, dtype=np.float32)
        for dy in (0, 1):
            for dx in (0, 1):
                out[dy::2, dx::2] = band_eq[tl[dy, dx]]
        return out

    return _cached(world, ("band_map", line.channel_qe, cfg.sensor), make)


def _add_spot(world: World, rate: np.ndarray, sample: SampleConfig, line: LaserLineConfig, power_mw: float,
              spot_mm: tuple[float, float], analyzer: float, exposure_s: float,
              floor_e: float) -> dict[str, Any]:
    """Add the laser spot's photon rate to ``rate`` (in place) inside its window; return a summary."""
    cfg = world.config
    p = cfg.optics.pixel_mm
    h, w = cfg.sensor.shape
    photons = power_mw * line.photons_per_mw_s()
    kappa = cfg.optics.exitance_to_pixel_mm2()
    x, y = pixel_grid((h, w), p)
    cx, cy = spot_mm
    # the table reaches the farthest image corner; it is sized in whole frame diagonals so that moving the
    # spot inside the frame reuses it
    far = math.hypot(max(abs(cx - x[0, 0]), abs(cx - x[0, -1])), max(abs(cy - y[0, 0]), abs(cy - y[-1, 0])))
    diag = math.hypot(x[0, -1] - x[0, 0], y[-1, 0] - y[0, 0]) + 2 * p
    table = _spot_table(world, sample, line, diag * max(1, math.ceil(far / diag)))
    skin_hb = 1.0
    if sample.kind == "skin":
        assert sample.skin is not None
        c_m, c_h = _pigments(world, sample)
        ci = int(np.clip(round(cy / p + (h - 1) / 2), 0, h - 1))
        cj = int(np.clip(round(cx / p + (w - 1) / 2), 0, w - 1))
        skin_hb = float(np.exp(-c_h[ci, cj] * sample.skin.b_hemoglobin[line.psf_channel]))
    # window: where the diffuse spot (depolarized: half passes the analyzer) exceeds the floor
    peak_gain = photons * kappa * float(np.max(line.channel_qe)) * exposure_s * 0.5 * skin_hb
    above = np.nonzero(table.R * peak_gain > floor_e)[0]
    summary: dict[str, Any] = {"power_mw": power_mw, "spot_mm": (cx, cy), "window_mm": 0.0}
    if sample.kind != "dark" and above.size:
        r_win = float(table.r[min(above[-1] + 1, table.r.size - 1)])
        summary["window_mm"] = r_win
        j0 = max(int(math.floor((cx - r_win) / p + (w - 1) / 2)), 0)
        j1 = min(int(math.ceil((cx + r_win) / p + (w - 1) / 2)) + 1, w)
        i0 = max(int(math.floor((cy - r_win) / p + (h - 1) / 2)), 0)
        i1 = min(int(math.ceil((cy + r_win) / p + (h - 1) / 2)) + 1, h)
        if j1 > j0 and i1 > i0:
            dx = x[:, j0:j1] - cx
            dy = y[i0:i1, :] - cy
            f_pol = sample.polarized_fraction if sample.subsurface else 0.0
            prof = _pixel_profile(table, dx, dy, p)  # float32
            # half the depolarized light passes the analyzer; f_pol leaves polarized (below)
            prof *= np.float32(photons * skin_hb * kappa * 0.5 * (1.0 - f_pol))
            prof *= _band_map(world, line)[i0:i1, j0:j1]
            if sample.kind == "skin":
                assert sample.skin is not None
                bm = float(sample.skin.b_melanin[line.psf_channel])
                prof *= np.exp(-c_m[i0:i1, j0:j1] * np.float32(bm))
            rate[i0:i1, j0:j1] += prof
            # polarized light of the beam, within 4 waists: the specular glint (microfacet lobe at a flat
            # normal) and the shallow subsurface light f_pol T_in Rd (short-path limit: the beam's profile)
            if _has_polarized(sample):
                t_i = math.radians(line.incidence_deg)
                a_i = math.radians(line.azimuth_deg)
                lv = np.array([math.sin(t_i) * math.cos(a_i), math.sin(t_i) * math.sin(a_i), math.cos(t_i)])
                glint_per_irr = shallow_per_irr = 0.0
                if sample.specular:
                    hv = _normalize((lv[0], lv[1], lv[2] + 1.0))
                    f_p = float(fresnel_rp(float(lv @ hv), sample.n))
                    d = float(beckmann(np.array(hv[2]), sample.surface.roughness))
                    # Cook-Torrance G with n = +z: min(1, 2 (n.h)(n.v)/(v.h), 2 (n.h)(n.l)/(v.h)), v.h = n.h
                    g = min(1.0, 2.0, 2.0 * lv[2])
                    # pi L = pi f_r E_surface, f_r = F D G / (4 (n.l)(n.v)); the beam's surface irradiance is
                    # P G(r) (every photon lands; the footprint's 1/cos elongation is neglected)
                    glint_per_irr = math.pi * f_p * d * g / (4.0 * lv[2])
                if f_pol > 0:
                    model = _sample_model(world, sample, 0.0)
                    rd = float(model.total(np.asarray(sample.theta()[line.psf_channel])))
                    t_in = 1.0 - float(fresnel_rp(math.cos(t_i), sample.n))
                    shallow_per_irr = f_pol * t_in * rd * skin_hb
                r_g = 4.0 * max(line.waist_mm, p) + 2 * p  # the beam is < exp(-32) of its peak beyond
                gj0 = max(int(math.floor((cx - r_g) / p + (w - 1) / 2)), j0)
                gj1 = min(int(math.ceil((cx + r_g) / p + (w - 1) / 2)) + 1, j1)
                gi0 = max(int(math.floor((cy - r_g) / p + (h - 1) / 2)), i0)
                gi1 = min(int(math.ceil((cy + r_g) / p + (h - 1) / 2)) + 1, i1)
                if gj1 > gj0 and gi1 > gi0:
                    gauss = _gauss_pixel(x[:, gj0:gj1] - cx, y[gi0:gi1, :] - cy, line.waist_mm, p)
                    beam = (photons * kappa) * gauss * _band_map(world, line)[gi0:gi1, gj0:gj1]
                    shallow = beam * shallow_per_irr
                    if sample.kind == "skin" and f_pol > 0:  # shallow light crosses the epidermis
                        assert sample.skin is not None
                        bm = float(sample.skin.b_melanin[line.psf_channel])
                        shallow = shallow * np.exp(-c_m[gi0:gi1, gj0:gj1] * np.float32(bm))
                    glint = beam * glint_per_irr + shallow
                    rate[gi0:gi1, gj0:gj1] += (analyzer * glint).astype(np.float32)
                    summary["glint_peak_rate"] = float(glint.max())
            summary["window_px"] = (i0, i1, j0, j1)
    return summary


# ----------------------------------------------------------------------------------------------------------
# frames
# ----------------------------------------------------------------------------------------------------------
def snapshot(world: World) -> dict[str, Any]:
    """The world state a frame depends on, as plain data (stored in frame metadata)."""
    cfg = world.config
    with world.lock:
        st = world.state
        return {
            "sample": st.sample,
            "analyzer_mech_deg": float(st.rotators.get(cfg.analyzer.rotator_key, 0.0)),
            "lens_cap": bool(st.lens_cap),
            "illumination": bool(getattr(st, "illumination", True)),
            "lasers": {name: {"on": bool(ls.on), "power_mw": float(ls.power_mw),
                              "spot_mm": [float(ls.spot_mm[0]), float(ls.spot_mm[1])]}
                       for name, ls in sorted(st.lasers.items())},
        }


def _check_settings(exposure_s: float, gain: float) -> tuple[float, float]:
    t, g = float(exposure_s), float(gain)
    if not math.isfinite(t) or t <= 0:
        raise ConfigError(f"exposure_s must be a finite number > 0 s, got {exposure_s!r}")
    if not math.isfinite(g) or g <= 0:
        raise ConfigError(f"gain must be a finite number > 0, got {gain!r}")
    return t, g


def photon_rate(world: World, exposure_s: float, gain: float = 1.0, *,
                state: dict[str, Any] | None = None) -> tuple[np.ndarray | None, dict[str, Any]]:
    """The noise-free photon rate at each pixel for the world's current state (or ``state``).

    Parameters
    ----------
    world : World
    exposure_s, gain : camera settings (they set the noise floor that decides what is skipped).
    state : a :func:`snapshot` dict; default: the world's state now.

    Returns
    -------
    rate : (H, W) float32 photons/s per pixel in its band, or None when no light reaches the sensor.
    info : what was rendered (analyzer angle, specular on/off, laser windows).
    """
    cfg = world.config
    t, g = _check_settings(exposure_s, gain)
    st = snapshot(world) if state is None else state
    sample = cfg.sample(st["sample"])
    sensor = Scene.sensor(world)
    theta = st["analyzer_mech_deg"] - cfg.analyzer.offset_deg
    trans = malus(theta, cfg.analyzer.extinction_ratio)
    floor_e = cfg.render.skip_floor_sigma * math.sqrt(cfg.sensor.read_noise_e**2
                                                      + cfg.sensor.dark_current_e_per_s * t)
    lasers_on = {n: v for n, v in st["lasers"].items() if v["on"] and v["power_mw"] > 0}
    lamp = st["illumination"] and not (cfg.light.off_while_laser and lasers_on)
    info: dict[str, Any] = {"analyzer_deg": theta, "analyzer_transmission": trans, "lamp": lamp,
                            "specular": False, "lasers": {}}
    if st["lens_cap"] or sample.kind == "dark":
        info["lamp"] = False
        return None, info
    rate: np.ndarray | None = None
    if lamp:
        rate = np.multiply(Scene.diffuse(world, sample), np.float32(0.5))
        bound = _specular_bound(world, sample)
        if bound > 0:
            e_max = (bound * max(cfg.light.band_irradiance()) * cfg.optics.exitance_to_pixel_mm2()
                     * trans * max(cfg.sensor.qe) * t)
            if e_max > floor_e:
                polarized = np.multiply(Scene.specular(world, sample), np.float32(trans))
                rate += polarized
                info["specular"] = True
    for name, ls in lasers_on.items():
        line = cfg.laser(name)
        if rate is None:
            rate = np.zeros(sensor.shape, dtype=np.float32)
        info["lasers"][name] = _add_spot(world, rate, sample, line, ls["power_mw"], tuple(ls["spot_mm"]),
                                         trans, t, floor_e)
    return rate, info


def render_frame(world: World, exposure_s: float, gain: float = 1.0, *,
                 frame_index: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Render one noisy raw frame of the world in its current state.

    Parameters
    ----------
    world : World
    exposure_s : exposure time, s (> 0).
    gain : analog gain factor (> 0).
    frame_index : index of the frame's noise stream; None: the world's next index.

    Returns
    -------
    mosaic : (H, W) uint16 Bayer mosaic (``config.sensor.bayer``), counts including the black level.
    meta : dict with frame_index, seed, config_digest, exposure_s, gain, state (a :func:`snapshot`),
        black_level, white_level, bit_depth, bayer, and ``render`` (what was rendered).
    """
    cfg = world.config
    t, g = _check_settings(exposure_s, gain)
    st = snapshot(world)
    if frame_index is None:
        frame_index = world.next_frame_index()
    rate, info = photon_rate(world, t, g, state=st)
    sensor = Scene.sensor(world)
    mosaic = sensor.expose(rate, t, g, rng=frame_rng(cfg.seed, frame_index))
    meta = {
        "frame_index": int(frame_index), "seed": cfg.seed, "config_digest": _digest(world),
        "exposure_s": t, "gain": g, "state": st, "black_level": cfg.sensor.black_level,
        "white_level": cfg.sensor.white_level, "bit_depth": cfg.sensor.bit_depth, "bayer": cfg.sensor.bayer,
        "pixel_mm": cfg.optics.pixel_mm, "render": info,
    }
    return mosaic, meta


def expected_frame(world: World, exposure_s: float, gain: float = 1.0) -> np.ndarray:
    """Noise-free mean counts of a frame in the world's current state, (H, W) float64 (black included)."""
    t, g = _check_settings(exposure_s, gain)
    rate, _ = photon_rate(world, t, g)
    return Scene.sensor(world).expected_counts(rate, t, g)


def _digest(world: World) -> str:
    return _cached(world, ("digest",), world.config.digest)


def regenerate(config: WorldConfig, meta: dict[str, Any]) -> np.ndarray:
    """Re-render the frame described by ``meta`` (from :func:`render_frame`) from ``config``, bit for bit.

    Raises
    ------
    ConfigError
        If ``config`` is not the configuration the frame was rendered with (digest mismatch).
    """
    from labrig.sim.world import LaserState, World

    if meta.get("config_digest") != config.digest():
        raise ConfigError("this frame was rendered with another world configuration (config_digest differs); "
                          "pass the configuration archived with the session")
    world = World(config)
    st = meta["state"]
    world.state.sample = st["sample"]
    world.state.rotators[config.analyzer.rotator_key] = st["analyzer_mech_deg"]
    world.state.lens_cap = st["lens_cap"]
    world.state.illumination = st["illumination"]
    for name, ls in st["lasers"].items():
        world.state.lasers[name] = LaserState(on=ls["on"], power_mw=ls["power_mw"],
                                              spot_mm=(ls["spot_mm"][0], ls["spot_mm"][1]))
    mosaic, _ = render_frame(world, meta["exposure_s"], meta["gain"], frame_index=meta["frame_index"])
    return mosaic
