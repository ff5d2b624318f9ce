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
7. Pressure blanching (the hemoglobin-reference protocol; off by default, and then absent from the frame
   metadata): ``World.set_blood_volume(v)`` multiplies the skin's hemoglobin map by v; ``World.set_glass``
   lays a clear slide on the sample, every photon rate times ``GLASS_TRANSMISSION`` (neutral); and
   ``World.set_subject_shift`` moves the scene by whole Bayer tiles (wrapping at the edges).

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

The pieces live beside this module: the reflection laws and the DCT convolution in
:mod:`labrig.sim.render_optics`, the cached scene parts (geometry, transport, transfers, pigments, specular factor)
in :mod:`labrig.sim.render_parts`, the laser spot in :mod:`labrig.sim.render_spot`; this module composes them
into scenes and frames (~640 lines: the forward model above, the ground truth and the plain reference
evaluation it is tested against stay beside each other).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.fft

from labrig.analysis.bayer import tile as bayer_tile
from labrig.analysis.psf_models import PSFModel
from labrig.errors import ConfigError
from labrig.sim.config import SampleConfig, WorldConfig
from labrig.sim.config_sample import GLASS_TRANSMISSION
from labrig.sim.render_optics import (
    TRANSFER_FLOOR,
    beckmann,
    blur,
    dct_lowpass,
    dct_transfer,
    fresnel_rp,
    idct_lowpass,
    malus,
    normalize,
)
from labrig.sim.render_parts import (
    TRANSPORTS,
    cached,
    geometry,
    has_polarized,
    named_model,
    nbytes,
    pigments,
    sample_model,
    sample_transfer,
    set_transport,
    shading_spectrum,
    shadow_lit,
    specular_bound,
    specular_factor,
    surface_shading,
    transport,
)
from labrig.sim.render_spot import RadialTable, add_spot, spot_table
from labrig.sim.samples import height_map, pigment_maps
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
    "TRANSFER_FLOOR",
]

# The scene's parts by the names this module gave them before they moved to labrig.sim.render_optics,
# render_parts and render_spot (tests/sim_world and bench/render.py reach them as render._name).
_normalize, _dct_lowpass, _idct_lowpass = normalize, dct_lowpass, idct_lowpass
_nbytes, _geometry, _shadow_lit, _pigments = nbytes, geometry, shadow_lit, pigments
_model, _sample_model, _sample_transfer = named_model, sample_model, sample_transfer
_RadialTable, _spot_table = RadialTable, spot_table


# ----------------------------------------------------------------------------------------------------------
# frame seeds
# ----------------------------------------------------------------------------------------------------------
def frame_rng(seed: int, frame_index: int) -> np.random.Generator:
    """The generator of frame ``frame_index``: ``default_rng(SeedSequence([seed, frame_index]))``."""
    if frame_index < 0:
        raise ConfigError(f"frame_index must be >= 0, got {frame_index!r}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(frame_index)]))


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
    geo = geometry(world, sample)
    if sample.kind == "white":
        for c, (r, e) in enumerate(zip(sample.reflectance, bands, strict=True)):
            for site in _sites(mosaic, c):
                np.multiply(geo.cos_i[site], np.float32(r * e), out=target(c, site))
        return out
    model = sample_model(world, sample, 0.0)
    rd = np.asarray(model.total(np.asarray(sample.theta())), dtype=np.float64)
    transfer = sample_transfer(world, sample)
    skin = sample.skin if sample.kind == "skin" else None
    if skin is not None:
        c_m, c_h = pigments(world, sample)
        trans = surface_shading(world, sample)
        e_in = np.empty(shape, dtype=np.float32)
    else:  # one forward transform for all bands
        spec = shading_spectrum(world, sample)
    keep = np.float32(1.0 - sample.polarized_fraction)  # the rest leaves polarized (_shallow_exitance)
    for c in range(3):
        hc = transfer[c]
        if skin is not None:
            # hemoglobin (dermis) before the blur, melanin (epidermis) after it
            np.multiply(c_h, np.float32(-skin.b_hemoglobin[c]), out=e_in)
            np.exp(e_in, out=e_in)
            e_in *= trans
            prod = dct_lowpass(e_in, hc.shape)
        else:
            prod = spec[:hc.shape[0], :hc.shape[1]].copy()
        prod *= hc
        blurred = idct_lowpass(prod, shape)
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
    model = sample_model(world, sample, 0.0)
    rd = np.asarray(model.total(np.asarray(sample.theta())), dtype=np.float64)
    trans = surface_shading(world, sample)
    bands = cfg.light.band_irradiance()
    out = np.stack([trans * np.float32(f * rd[c] * bands[c]) for c in range(3)])
    if sample.kind == "skin":
        assert sample.skin is not None
        c_m, _ = pigments(world, sample)
        for c in range(3):
            out[c] *= np.exp(-c_m * np.float32(sample.skin.b_melanin[c]))
    return out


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
        return cached(world, ("sensor", cfg.sensor, cfg.seed), lambda: Sensor(cfg.sensor, seed=cfg.seed))

    @staticmethod
    def diffuse(world: World, sample: SampleConfig) -> np.ndarray:
        """Diffuse photon rate at each pixel (its own band), before the analyzer; (H, W) float32."""
        cfg = world.config
        key = ("diffuse_mosaic", sample, cfg.light, cfg.optics, cfg.sensor.shape, cfg.sensor.bayer, cfg.seed)

        def make() -> np.ndarray:
            out = _diffuse_exitance(world, sample, mosaic=cfg.sensor.bayer)
            out *= np.float32(cfg.optics.exitance_to_pixel_mm2())
            return out

        return cached(world, key, make)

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
                spec = np.multiply(_pairs(specular_factor(world, sample)), rows).reshape(cfg.sensor.shape)
            else:
                spec = np.zeros(cfg.sensor.shape, dtype=np.float32)
            shallow = _shallow_exitance(world, sample)
            if shallow is not None:
                spec += _mosaic(shallow, cfg.sensor.bayer) * np.float32(kappa)
            return spec

        return cached(world, key, make)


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
    geo = geometry(world, sample)
    model = theta = rd = None
    shading = geo.cos_i
    if sample.subsurface:
        model = sample_model(world, sample, 0.0)
        theta = np.asarray(sample.theta(), dtype=np.float64)
        rd = np.asarray(model.total(theta), dtype=np.float64)
        shading = surface_shading(world, sample)
    c_m = c_h = None
    if sample.kind == "skin":
        c_m, c_h = pigments(world, sample)
    spec = Scene.specular(world, sample) if has_polarized(sample) \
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
    Shadows are the same discrete ray march (:func:`shadow_lit`) on the whole frame.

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
    lv = normalize(cfg.light.direction())
    cos_i = np.clip(nx * lv[0] + ny * lv[1] + nz * lv[2], 0.0, None)
    cos_i *= shadow_lit(cuts, lv.astype(np.float32), p)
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
        model = sample_model(world, sample, 0.0)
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
        hv = normalize((lv[0], lv[1], lv[2] + 1.0))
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
        } | _press_snapshot(st)


def _press_snapshot(st: Any) -> dict[str, Any]:
    """The pressure-blanching state (blood volume, glass, subject shift), only where it is not the default,
    so that every frame rendered without it keeps the metadata it always had."""
    out: dict[str, Any] = {}
    if float(st.blood_volume) != 1.0:
        out["blood_volume"] = float(st.blood_volume)
    if st.glass:
        out["glass"] = True
    if tuple(st.shift_px) != (0, 0):
        out["shift_px"] = [int(st.shift_px[0]), int(st.shift_px[1])]
    return out


def with_blood_volume(sample: SampleConfig, volume: float) -> SampleConfig:
    """``sample`` with its hemoglobin density multiplied by ``volume`` (skin only; others unchanged). The
    hemoglobin map is base x exp(sigma z - sigma^2/2) of a seeded field z (:func:`labrig.sim.samples.pigment_maps`),
    so scaling the base scales the map, texture kept: c_H -> volume c_H at every pixel."""
    if volume == 1.0 or sample.kind != "skin" or sample.skin is None:
        return sample
    skin = dataclasses.replace(sample.skin, hemoglobin_base=sample.skin.hemoglobin_base * float(volume))
    return dataclasses.replace(sample, skin=skin)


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
    sample = with_blood_volume(cfg.sample(st["sample"]), float(st.get("blood_volume", 1.0)))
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
        bound = specular_bound(world, sample)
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
        info["lasers"][name] = add_spot(world, rate, sample, line, ls["power_mw"], tuple(ls["spot_mm"]),
                                         trans, t, floor_e)
    if rate is not None and st.get("glass"):
        rate = rate * np.float32(GLASS_TRANSMISSION)  # neutral: a flat density on every channel
        info["glass"] = GLASS_TRANSMISSION
    if rate is not None and st.get("shift_px"):
        rate = np.roll(rate, tuple(int(v) for v in st["shift_px"]), axis=(0, 1))  # whole Bayer tiles
        info["shift_px"] = list(st["shift_px"])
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
    return cached(world, ("digest",), world.config.digest)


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
    world.state.blood_volume = float(st.get("blood_volume", 1.0))
    world.state.glass = bool(st.get("glass", False))
    shift = st.get("shift_px", (0, 0))
    world.state.shift_px = (int(shift[0]), int(shift[1]))
    for name, ls in st["lasers"].items():
        world.state.lasers[name] = LaserState(on=ls["on"], power_mw=ls["power_mw"],
                                              spot_mm=(ls["spot_mm"][0], ls["spot_mm"][1]))
    mosaic, _ = render_frame(world, meta["exposure_s"], meta["gain"], frame_index=meta["frame_index"])
    return mosaic
