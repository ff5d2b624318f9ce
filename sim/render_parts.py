"""The cached parts of the simulated scene that :mod:`labrig.sim.render` composes: the world's render cache, the
surface geometry under the lamp (normals, shadows, shading), the subsurface transport and its transfer, the skin's
pigment maps and the specular factor. Each is kept in ``world.cache`` keyed by the configuration parts it depends on."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.fft

from labrig.analysis.psf_models import PSFModel, get_model
from labrig.errors import ConfigError
from labrig.sim.config import SampleConfig
from labrig.sim.render_optics import (
    DIRECT_TRANSFER_PX,
    WORKERS,
    band_limit,
    beckmann32,
    dct_grid,
    dct_transfer,
    fill_transfer,
    fresnel_rp,
    normalize,
    table_freqs,
    transfer_tables,
)
from labrig.sim.samples import height_map, pigment_maps

if TYPE_CHECKING:
    from labrig.sim.world import World


@dataclass
class Geometry:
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


def nbytes(value: Any) -> int:
    """Bytes of the arrays a cache entry holds: an array, a tuple or list of entries, or an object's array
    attributes (the geometry, the sensor's response and dark maps, a spot's radial table)."""
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(nbytes(v) for v in value)
    attrs = getattr(value, "__dict__", None)
    if attrs:
        return sum(int(v.nbytes) for v in attrs.values() if isinstance(v, np.ndarray))
    return 0


def cached(world: World, key: tuple[Any, ...], make: Any) -> Any:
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
        total = sum(nbytes(v) for v in cache.values())
        for old in list(cache):
            if total <= budget:
                break
            size = nbytes(cache[old])
            if old != key and size:
                del cache[old]
                total -= size
    return val


def shadow_lit(cuts: np.ndarray, light_dir: np.ndarray, pixel_mm: float) -> np.ndarray:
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


def relief_window(cuts: np.ndarray) -> tuple[slice, slice]:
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


def geometry_key(world: World, sample: SampleConfig) -> tuple[Any, ...]:
    cfg = world.config
    return ("geometry", sample.surface, cfg.light.direction(), cfg.optics.pixel_mm, cfg.sensor.shape)


def geometry(world: World, sample: SampleConfig) -> Geometry:
    """Normals, lamp incidence and shadows of the sample's surface (shared by samples with one surface)."""
    cfg = world.config

    def make() -> Geometry:
        p = cfg.optics.pixel_mm
        shape = cfg.sensor.shape
        surf = sample.surface
        base, cuts = height_map(surf, shape, p)
        lv = normalize(cfg.light.direction()).astype(np.float32)
        cut_win = relief_window(cuts)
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
            return Geometry(cos_i, win, empty, empty, empty, 1.0)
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
            cos_i[cut_win] *= shadow_lit(cuts[cut_win], lv, p)
        nz_min = float(np.min(nz, where=cos_i[win] > 0, initial=1.0))  # 1: flat pixels, or none lit
        return Geometry(cos_i, win, nx, ny, nz, nz_min)

    return cached(world, geometry_key(world, sample), make)


def surface_shading(world: World, sample: SampleConfig) -> np.ndarray:
    """Irradiance factor entering the sample, T_p(theta_i) cos(theta_i) * lit, (H, W) float32 (cached;
    shared by samples with one surface and index)."""

    def make() -> np.ndarray:
        geo = geometry(world, sample)
        out = np.empty_like(geo.cos_i)
        if geo.nx.size < out.size:  # outside the window every pixel has the flat value
            lz = np.full(1, normalize(world.config.light.direction()).astype(np.float32)[2])
            out.fill(((1.0 - fresnel_rp(lz, sample.n)).astype(np.float32) * lz)[0])
        ci = geo.cos_i[geo.window]
        t = fresnel_rp(ci, sample.n)
        np.subtract(1.0, t, out=t)
        t *= ci
        out[geo.window] = t
        return out

    return cached(world, ("shading", geometry_key(world, sample), sample.n), make)


def named_model(world: World, name: str, n: float, waist_mm: float) -> PSFModel:
    if name in ("dipole", "multipole"):
        settings: dict[str, Any] = {"n": n, "beam_waist_mm": waist_mm}
    else:
        settings = {"beam_waist_mm": waist_mm}
    return cached(world, ("psf_model", name, n, waist_mm), lambda: get_model(name, **settings))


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


def exact_transport(world: World, sample: SampleConfig) -> bool:
    """Whether the sample's subsurface PSF is rendered by exact transport: the world asks for it and the
    sample's PSF is the physical one of its (mua, musp, g, n) (psf_model "dipole" without psf_theta:
    the default), not an explicitly given shape model."""
    return sample.psf_model == "dipole" and sample.psf_theta is None and transport(world) == "exact"


def sample_model(world: World, sample: SampleConfig, waist_mm: float) -> PSFModel:
    """The model the sample's subsurface light is rendered with (pencil beam for waist 0).

    Exact transport: the ``mc`` model (analysis/psf_mc.py) on the "world" tables (Monte Carlo runs
    independent of the "fit" tables that fits use), in the camera's detection (crossed analyzer, normal
    view: docs/physics.md, "The camera's view of the spot"), for the sample's g and n."""
    if not exact_transport(world, sample):
        return named_model(world, sample.psf_model, sample.n, waist_mm)

    def make() -> PSFModel:
        from labrig.errors import InputError

        try:
            return get_model("mc", g=sample.g, n=sample.n, detection="camera", table="world",
                             beam_waist_mm=waist_mm)
        except InputError as err:
            raise ConfigError(f"samples[{sample.id}]: {err}; or render this world with the dipole "
                              "(render.transport = 'dipole', labrig.sim.render.set_transport)") from None

    return cached(world, ("psf_model", "mc", sample.g, sample.n, waist_mm), make)


def transport_key(world: World, sample: SampleConfig) -> tuple[Any, ...]:
    return ("exact", sample.g) if exact_transport(world, sample) else (sample.psf_model,)


def sample_transfer(world: World, sample: SampleConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sample's transfer per band on the DCT-II grid, each only over the top-left block (K_y, K_x) of
    frequencies where |H| exceeds ``TRANSFER_FLOOR`` (all of the grid on small frames); float32, cached."""
    cfg = world.config
    shape = cfg.sensor.shape
    p = cfg.optics.pixel_mm
    key = ("transfer", transport_key(world, sample), sample.n, sample.theta(), shape, p)

    def make() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        model = sample_model(world, sample, 0.0)
        if shape[0] * shape[1] <= DIRECT_TRANSFER_PX:
            full = dct_transfer(model, np.asarray(sample.theta()), shape, p)
            return full[0], full[1], full[2]
        f_tab, _, _ = table_freqs(shape, p)
        blocks = []
        for table in transfer_tables(model, sample.theta(), f_tab):
            block = (band_limit(f_tab, table[0], shape[0], p), band_limit(f_tab, table[0], shape[1], p))
            index, weight = dct_grid(shape, p, block)
            blocks.append(fill_transfer(np.empty(block, dtype=np.float32), table, index, weight))
        return blocks[0], blocks[1], blocks[2]

    return cached(world, key, make)


def pigments(world: World, sample: SampleConfig) -> tuple[np.ndarray, np.ndarray]:
    cfg = world.config
    assert sample.skin is not None
    key = ("pigments", sample.id, sample.skin, cfg.seed, cfg.sensor.shape, cfg.optics.pixel_mm)
    return cached(world, key, lambda: pigment_maps(sample.skin, cfg.sensor.shape, cfg.optics.pixel_mm,
                                                    seed=cfg.seed, sample_id=sample.id))


def shading_spectrum(world: World, sample: SampleConfig) -> np.ndarray:
    """dctn (type 2, ortho) of :func:`surface_shading`, float32 (cached, and shared by the samples with the same
    surface and index: one forward transform for all their bands). Always the whole transform, which each
    sample slices: a block computed for one sample's band limit would differ from another's in round-off,
    and frames must not depend on which samples the cache has seen."""
    return cached(world, ("shading_dct", geometry_key(world, sample), sample.n),
                   lambda: scipy.fft.dctn(surface_shading(world, sample), type=2, norm="ortho", workers=WORKERS))


def has_polarized(sample: SampleConfig) -> bool:
    """Whether any light from this sample keeps its polarization (surface reflection or shallow paths)."""
    surface = sample.specular and sample.kind not in ("white", "dark")
    return surface or (sample.polarized_fraction > 0 and sample.subsurface)


def specular_factor(world: World, sample: SampleConfig) -> np.ndarray:
    """S / E_perp: Lambertian-equivalent specular exitance per unit beam irradiance, (H, W) float32 (cached,
    shared by samples with one surface and index: do not modify).

    Evaluated in float32 (relative error ~1e-6, tested against a float64 evaluation), over the geometry's
    window only: flat pixels outside it share one value.
    """
    return cached(world, ("specular_factor", geometry_key(world, sample), sample.n),
                   lambda: make_specular_factor(world, sample))


def make_specular_factor(world: World, sample: SampleConfig) -> np.ndarray:
    cfg = world.config
    geo = geometry(world, sample)
    lv = normalize(cfg.light.direction())
    hv = normalize((lv[0], lv[1], lv[2] + 1.0))  # half vector of l and v = +z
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
        s = beckmann32(n_h, m)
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


def specular_bound(world: World, sample: SampleConfig) -> float:
    """Upper bound of S / E_perp over the frame: pi F_p D_max / (4 nz_min), D_max = 1/(pi m^2), G <= 1
    (plus f max Rd for shallow polarized subsurface light)."""
    bound = 0.0
    if sample.polarized_fraction > 0 and sample.subsurface:  # shallow light: f Rd T_p cos <= f max Rd
        model = sample_model(world, sample, 0.0)
        bound += sample.polarized_fraction * float(np.max(model.total(np.asarray(sample.theta()))))
    if not sample.specular or sample.kind in ("dark", "white"):
        return bound
    cfg = world.config
    geo = geometry(world, sample)
    lv = normalize(cfg.light.direction())
    hv = normalize((lv[0], lv[1], lv[2] + 1.0))
    f_p = float(fresnel_rp(float(lv @ hv), sample.n))
    m = sample.surface.roughness
    return bound + math.pi * f_p / (math.pi * m * m) / (4.0 * geo.nz_min)
