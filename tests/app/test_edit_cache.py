"""labrig.analysis.edit_cache: the cached skin edit gives edit_skin's image for every basis, target, gain cap and
JND setting, in any order of changes, with the skin's feathered edge filled and blended; its radius is
kernel_radius_px's; the app's previews are retouch's on the crop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from labrig.analysis import kernels
from labrig.analysis.basis import DEFAULT_HEMOGLOBIN, DEFAULT_MELANIN
from labrig.analysis.edit_cache import (
    PAD_RULE,
    SkinEditCache,
    _mix,
    _probe,
    _radial_power,
    _rings,
    _smooth_len,
    _tabled,
    probe_pad_px,
    probe_radius_px,
)
from labrig.analysis.kernels import kernel_radius_px
from labrig.analysis.skin_edit import capped_targets, edit_skin
from labrig.analysis.spectra import PowerLaw, frequency_radius, radial_power_spectrum
from labrig.analysis.translucency import Edits, parse_psf_spec
from labrig.errors import InputError
from labrig.retouch import prepare, retouch
from labrig.ui import photos
from labrig.ui.app.state import EditSettings, plane_from_vector, vector_from_plane

SOURCE = parse_psf_spec(photos.SOURCE_PSF)


def _turned(v, d1, d2):
    p1, p2 = plane_from_vector(v)
    return vector_from_plane(p1 + d1, p2 + d2)


BASES = [np.column_stack([DEFAULT_MELANIN / np.linalg.norm(DEFAULT_MELANIN),
                          DEFAULT_HEMOGLOBIN / np.linalg.norm(DEFAULT_HEMOGLOBIN), np.ones(3)]),
         np.column_stack([_turned(DEFAULT_MELANIN, 0.03, -0.01), _turned(DEFAULT_HEMOGLOBIN, -0.02, 0.02), np.ones(3)])]


def _patch(h=64, w=80, seed=3, full=False):
    """A textured skin patch near the frame's edge with a feathered weight (so the fill and the blend act)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    weight = (np.ones((h, w)) if full else
              np.clip(1.2 - np.hypot((yy - 20) / 16, (xx - 58) / 22), 0, 1)).astype(np.float32)
    d = 0.6 * np.array([0.41, 0.36, 0.84]) + (0.3 + 0.05 * rng.standard_normal((h, w, 1))) * np.array(
        [0.30, 0.68, 0.67]) + 0.1 * rng.standard_normal((h, w, 1))
    rgb = 0.9 * np.exp(-d)
    return prepare(rgb, "linear16", basis="default", mask=weight, pixel_mm=0.1)


def _close(a, ref):
    assert a.shape == ref.shape
    assert float(np.max(np.abs(a - ref))) <= 1e-12 * float(np.max(np.abs(ref)))


# (basis, target, max_gain, edits): blur, sharpen (capped at 2 and 1.3, and uncapped), JND edits, a basis change
# back and forth; each after the one before, so every cache level is hit and missed
SEQUENCE = [
    (0, 2.0, 2.0, None),
    (0, 2.0, 2.0, Edits(melanin=1.0, hemoglobin=-2.0, shading=0.5)),
    (0, 0.6, 2.0, Edits(melanin=1.0, hemoglobin=-2.0, shading=0.5)),
    (0, 0.6, np.inf, None),
    (1, 0.6, 1.3, Edits(hemoglobin=3.0)),
    (1, 1.15, 2.0, None),
    (0, 2.0, 2.0, Edits(shading=-1.0)),
    (1, 1.15, 2.0, Edits(melanin=-4.0)),
]


@pytest.mark.parametrize("full, p, replica, size", [(False, 0.1, True, (64, 80)), (True, 0.1, True, (64, 80)),
                                                     (False, 0.8, True, (64, 80)), (False, 0.1, False, (64, 80)),
                                                     (False, 0.1, True, (67, 83))],
                         ids=["feathered", "skin-fills-box", "feathered-coarse", "engine-path", "feathered-prime-box"])
def test_cached_edit_is_edit_skin(full, p, replica, size):
    prep = _patch(h=size[0], w=size[1], full=full)
    # (the box-filling case keeps one change and no spectrum: every eviction path runs)
    small = {"keep": 1, "spectra_bytes": 1} if full else {}
    ec = SkinEditCache(prep.rgb, prep.skin, SOURCE, p, density_noise=prep.density_noise, replica=replica, **small)
    try:
        for bi, k, gain, ed in SEQUENCE + SEQUENCE[:3]:
            tgt = SOURCE.scaled(k)
            ref = edit_skin(prep.rgb, prep.skin, SOURCE, tgt, p, basis=BASES[bi], density_noise=prep.density_noise,
                            edits=ed, max_gain=gain).image
            _close(ec.edit(BASES[bi], tgt, edits=ed, max_gain=gain), ref)
    finally:
        ec.close()
    # the replica of the engine's steps checked itself against the engine on its first change (and would have
    # handed every change to the engine had it differed): it must have reproduced it
    assert ec.replica == replica
    if not replica:
        return
    plans = {key for bs in ec._bases.values() for m in [bs.shading, *bs.hemoglobin] if m is not None
             for key in m.spectra}
    h, w = ec.xb.shape[:2]
    if not (_smooth_len(h) and _smooth_len(w)):
        # a box of 48 x 59 (59 prime): the engine's exact mirror frame (96 x 118, rfft2), which the cache takes as
        # the DCT-II frame it equals (to the FFTs' rounding)
        assert "dct" in plans
    elif full:
        assert len(plans) <= 1
    elif p < 0.5:  # a kernel as wide as the box: the exact mirror frame (or the engine's DCT frame)
        assert any(k == "dct" or k[1:4:2] == (2 * h, 2 * w) for k in plans)
    else:  # a narrower kernel: a padded frame (or the DCT frame)
        assert any(k == "dct" or (0 < k[0] and k[1] < 2 * h) for k in plans)


def test_cached_edit_float32_and_estimated_noise():
    prep = _patch()
    tgt = SOURCE.scaled(2.0)
    ed = Edits(hemoglobin=2.0)
    for dn in (prep.density_noise, None):
        ec = SkinEditCache(prep.rgb, prep.skin, SOURCE, 0.1, density_noise=dn, dtype=np.float32)
        ref = edit_skin(prep.rgb, prep.skin, SOURCE, tgt, 0.1, basis=BASES[1], density_noise=dn, edits=ed,
                        dtype=np.float32).image
        _close(ec.edit(BASES[1], tgt, edits=ed), ref)
        ec.close()


def test_refused_inputs_are_edit_skins_errors():
    prep = _patch()
    ec = SkinEditCache(prep.rgb, prep.skin, SOURCE, 0.1, density_noise=prep.density_noise)
    bm = DEFAULT_MELANIN / np.linalg.norm(DEFAULT_MELANIN)
    bad = np.column_stack([bm, _turned(bm, 1e-6, 0.0), np.ones(3)])  # b_H within 1e-6 of b_M
    with pytest.raises(InputError, match="nearly singular"):
        ec.edit(bad, SOURCE.scaled(2.0))
    with pytest.raises(InputError, match="gain cap"):
        ec.edit(BASES[0], SOURCE.scaled(2.0), max_gain=0.5)
    ec.close()
    no_skin = dataclasses.replace(prep.skin, weight=np.zeros_like(prep.skin.weight))
    with pytest.raises(InputError, match="nothing to edit"):
        SkinEditCache(prep.rgb, no_skin, SOURCE, 0.1).edit(BASES[0], SOURCE.scaled(2.0))


@pytest.mark.parametrize("k, gain, pixel_mm, nsr, noise, max_px", [
    (2.0, 2.0, 0.1, PowerLaw(1e-3, 2.5), 0.01, 80),
    (0.6, 2.0, 0.1, PowerLaw(1e-3, 2.5), 0.01, 80),
    (0.6, np.inf, 0.25, PowerLaw(3e-4, 3.0), 0.002, 141),
    (1.15, 2.0, 0.05, None, 0.0, None),  # no cap on the probes' count: coarser probes run
    (4.0, 2.0, 0.02, PowerLaw(1e-3, 2.0), 0.005, None),
])
def test_probe_radius_is_kernel_radius(k, gain, pixel_mm, nsr, noise, max_px):
    src = SOURCE.transfers()
    tgt = capped_targets(SOURCE, SOURCE.scaled(k), gain)
    raw = SOURCE.scaled(k).transfers()
    for c in range(3):
        cap = None if not np.isfinite(gain) else (raw[c], src[c], gain)
        ref = kernel_radius_px(src[c], tgt[c], pixel_mm, nsr=nsr, noise=noise, max_px=max_px)
        assert probe_radius_px(src[c], tgt[c], pixel_mm, nsr=nsr, noise=noise, max_px=max_px, cap=cap) == ref
        assert probe_radius_px(src[c], raw[c], pixel_mm, nsr=nsr, noise=noise, max_px=max_px) == kernel_radius_px(
            src[c], raw[c], pixel_mm, nsr=nsr, noise=noise, max_px=max_px)
        if PAD_RULE:  # the engine's padding rule, for maps of several ranges
            for value_range in (0.0, 0.05, 1.0, 30.0):
                ref = kernels.pad_radius_px(src[c], tgt[c], pixel_mm, value_range=value_range, noise=noise, nsr=nsr,
                                            max_px=max_px)
                assert probe_pad_px(src[c], tgt[c], pixel_mm, value_range=value_range, noise=noise, nsr=nsr,
                                    max_px=max_px, cap=cap) == ref


# a grid of targets around the app's slider (blur and sharpen, capped and not) at the preview pitches: the radius
# found from the probe's DCT-I quarter is the engine's from its full inverse rfft2 (9720 such cases checked)
@pytest.mark.parametrize("k", [0.3, 0.7, 1.3, 2.0, 4.5])
@pytest.mark.parametrize("pixel_mm", [0.125, 0.25, 0.5])
def test_probe_radius_on_a_grid_of_targets(k, pixel_mm):
    src, raw = SOURCE.transfers(), SOURCE.scaled(k).transfers()
    tgt = capped_targets(SOURCE, SOURCE.scaled(k), 2.0)
    nsr, noise = PowerLaw(1e-3, 2.5), 0.004
    for c in range(3):
        for max_px in (141, 266):
            ref = kernel_radius_px(src[c], tgt[c], pixel_mm, nsr=nsr, noise=noise, max_px=max_px)
            got = probe_radius_px(src[c], tgt[c], pixel_mm, nsr=nsr, noise=noise, max_px=max_px, cap=(raw[c], src[c], 2.0))
            assert got == ref
            if PAD_RULE:
                ref = kernels.pad_radius_px(src[c], tgt[c], pixel_mm, value_range=0.3, noise=noise, nsr=nsr,
                                            max_px=max_px)
                assert probe_pad_px(src[c], tgt[c], pixel_mm, value_range=0.3, noise=noise, nsr=nsr, max_px=max_px,
                                    cap=(raw[c], src[c], 2.0)) == ref


@pytest.mark.parametrize("probe, m", [(512, 1), (512, 4), (64, 16), (63, 1)])
def test_probe_rings_are_the_full_probes(probe, m):
    """The ring sums of |k| from the probe's quarter (a DCT-I, each sample counted for the pixels it stands for)
    are those of the full probe (its inverse rfft2 shifted, as kernel_radius_px forms them), to rounding; an odd
    probe takes the full grid."""
    src = SOURCE.transfers()[1]
    tgt = SOURCE.scaled(1.7).transfers()[1]
    nsr, noise, p = PowerLaw(1e-3, 2.5), 0.004, 0.125
    got = _rings(src, tgt, p, m, probe, nsr, noise, None, 1)
    # the engine's operations, written out here on the full grid
    q = p * m
    fr = frequency_radius((probe, probe), q)
    kf = kernels.wiener_kernel(fr, src, tgt, kernels.wiener_lambda(nsr, noise, fr))
    if m > 1:
        kf = kf * np.exp(-2.0 * (np.pi * q * fr) ** 2)
    k = np.fft.fftshift(np.fft.irfft2(kf, s=(probe, probe)))
    yy, xx = np.indices((probe, probe))
    rr = np.rint(np.hypot(yy - probe // 2, xx - probe // 2)).astype(np.int64).ravel()
    ref = np.bincount(rr, weights=np.abs(k).ravel())
    assert got.shape == ref.shape
    assert np.allclose(got, ref, rtol=1e-12, atol=1e-14 * ref.sum())
    assert (_probe(p, m, probe).mult is None) == (probe % 2 == 1)


def test_tabled_transfer_is_the_transfer_bit_for_bit():
    """A transfer with its values looked up is the transfer: equal, the same hash (kernel_table's cache keys), and
    the same values on a frequency array seen before, a copy each time (a caller may write to it), and on a new
    one."""
    src = SOURCE.transfers()[0]
    t = _tabled(src)
    assert t == src and hash(t) == hash(src) and _tabled(None) is None
    f = np.arange(12041) * 0.0125
    first = t(f)
    np.testing.assert_array_equal(first, src(f))
    first[:] = -1.0
    np.testing.assert_array_equal(t(np.arange(12041) * 0.0125), src(f))  # seen before: the kept values, not first
    g = f * 1.5
    np.testing.assert_array_equal(t(g), src(g))


@pytest.mark.parametrize("shape, p", [((266, 265), 0.125), ((141, 141), 0.25), ((37, 90), 0.5)])
def test_radial_power_is_radial_power_spectrum_bit_for_bit(shape, p):
    """The maps' radial spectra with their bins kept are spectra.radial_power_spectrum's, bit for bit, also on the
    second call of a shape (the kept bins); a non-finite map is refused as it refuses it."""
    rng = np.random.default_rng(shape[0])
    for _ in range(2):
        x = np.exp(-rng.normal(0.0, 0.3, size=shape))
        for a, b in zip(_radial_power(x, p, 40, 1), radial_power_spectrum(x, p, nbins=40, workers=1), strict=True):
            np.testing.assert_array_equal(a, b)
    x[3, 4] = np.nan
    with pytest.raises(InputError):
        _radial_power(x, p, 40, 1)


def test_mix_is_tensordot_bit_for_bit():
    rng = np.random.default_rng(5)
    b = np.column_stack([BASES[1][:, 0], BASES[1][:, 1], np.ones(3)])
    for shape in [(266, 265), (141, 141), (7, 5000), (3000, 2)]:
        d = rng.standard_normal(shape + (3,))
        assert np.array_equal(_mix(d, np.linalg.inv(b).T), np.tensordot(d, np.linalg.inv(b).T, axes=1))
        cf = np.moveaxis(d, -1, 0)  # edit_skin's second product: the basis times the filled components
        assert np.array_equal(_mix(np.moveaxis(cf, 0, -1), b.T), np.moveaxis(np.tensordot(b, cf, axes=1), 0, -1))


def test_app_preview_is_retouch_on_the_crop(app):
    st = app.state
    bm, bh = BASES[1][:, 0], BASES[1][:, 1]
    for level in (1, 0):
        lv = st.levels[level]
        for e in (EditSettings(scale=1.7), EditSettings(scale=1.7, hemoglobin=2.0, shading=-1.0),
                  EditSettings(scale=0.7, max_gain=1.5)):
            img = st.preview(level, bm, bh, e)
            prep = dataclasses.replace(lv.crop, basis=st.choice(bm, bh))
            ref = retouch(prep, st.source, st.target(e), lv.pixel_mm, edits=e.edits(), max_gain=e.max_gain).image
            _close(img, ref)


def test_jnd_steps_of_a_passed_basis_are_dropped_and_found_when_asked():
    """A dragged handle makes a basis per frame: the JND steps of a basis whose turn on the JND thread has not come
    are dropped when the next basis arrives, and found when a JND edit asks for them (the same image)."""
    import threading

    prep = _patch()
    tgt = SOURCE.scaled(2.0)
    ec = SkinEditCache(prep.rgb, prep.skin, SOURCE, 0.1, density_noise=prep.density_noise)
    gate = threading.Event()
    try:
        ec.edit(BASES[0], tgt)
        ec._jnd_pool.submit(gate.wait, 30)  # the JND thread busy: what is submitted next waits its turn
        turned = [np.column_stack([_turned(BASES[0][:, 0], 0.004 * i, 0.0), BASES[0][:, 1], np.ones(3)])
                  for i in (1, 2, 3)]
        for b in turned:
            ec.edit(b, tgt)
        steps = [ec._bases[tuple(b.ravel())].jnd for b in turned]
        assert steps[0] is None and steps[1] is None  # dropped, not queued
        assert steps[2] is not None and not steps[2].done()  # the latest waits its turn
        gate.set()
        ed = Edits(hemoglobin=2.0, shading=-1.0)
        for b in (turned[0], turned[2]):
            ref = edit_skin(prep.rgb, prep.skin, SOURCE, tgt, 0.1, basis=b, density_noise=prep.density_noise,
                            edits=ed).image
            _close(ec.edit(b, tgt, edits=ed), ref)
    finally:
        gate.set()
        ec.close()


def test_jpeg_noise_is_edit_skins(tmp_path):
    """With a JPEG's noise per frequency (edit_skin's ``jpeg_noise``) the changes are the engine's, regularized by
    that model: the image is edit_skin's, and not the white level's."""
    pil = pytest.importorskip("PIL.Image")
    if "astronaut" not in photos.available():
        pytest.skip("scikit-image not installed")
    from labrig.imageio import read_image
    from labrig.retouch import basis_matrix

    codes = np.asarray(pil.open(photos.photo_path("astronaut")).convert("RGB"))[60:190, 160:290]
    path = tmp_path / "face.jpg"
    pil.fromarray(codes).save(path, "JPEG", quality=75, subsampling="4:2:0")
    img = read_image(path)
    p = photos.PIXEL_MM
    prep = prepare(img.rgb, img.encoding, pixel_mm=p, chroma_subsampling=img.chroma_subsampling, jpeg=img.jpeg)
    assert prep.jpeg_noise is not None
    b = basis_matrix(prep.basis)
    ec = SkinEditCache(prep.rgb, prep.skin, SOURCE, p, density_noise=prep.density_noise, jpeg_noise=prep.jpeg_noise)
    try:
        for k, ed in ((0.5, None), (0.5, Edits(hemoglobin=2.0)), (2.0, None)):
            ref = edit_skin(prep.rgb, prep.skin, SOURCE, SOURCE.scaled(k), p, basis=b,
                            density_noise=prep.density_noise, edits=ed, jpeg_noise=prep.jpeg_noise).image
            _close(ec.edit(b, SOURCE.scaled(k), edits=ed), ref)
            if k == 0.5 and ed is None:
                white = edit_skin(prep.rgb, prep.skin, SOURCE, SOURCE.scaled(k), p, basis=b,
                                  density_noise=prep.density_noise).image
                assert float(np.max(np.abs(white - ref))) > 1e-3  # the model is what regularizes
        assert not ec.replica
    finally:
        ec.close()
    with pytest.raises(InputError, match="jpeg_noise"):
        SkinEditCache(prep.rgb, prep.skin, SOURCE, p, density_noise=prep.density_noise, jpeg_noise="q75")


@pytest.mark.parametrize("full", [False, True], ids=["feathered", "skin-fills-box"])
def test_compose_parts_are_the_edit_of_every_jnd_setting(full):
    """A + f W (SkinEditCache.compose_parts, f from the JND steps of jnd_future and the basis) is edit_skin's image
    for each JND setting of a basis and target, and A does not depend on the basis."""
    prep = _patch(full=full)
    cache = SkinEditCache(prep.rgb, prep.skin, SOURCE, 0.1, density_noise=prep.density_noise)
    targets = [SOURCE.scaled(2.0), SOURCE.scaled(0.6)]
    a_first = None
    for bi, ti, gain in [(0, 0, 2.0), (1, 1, 1.3), (0, 1, np.inf)]:
        b = BASES[bi]
        a, w = cache.compose_parts(b, targets[ti], max_gain=gain)
        if a_first is None:
            a_first = a
        assert np.array_equal(a, a_first)
        none, w2 = cache.compose_parts(b, targets[ti], max_gain=gain, base=False)
        assert none is None and np.array_equal(w2, w)
        steps = cache.jnd_future(b).result()
        for m, h, s in [(0.0, 0.0, 0.0), (1.0, -2.0, 0.5), (-4.0, 3.0, -1.5)]:
            e = Edits(melanin=m, hemoglobin=h, shading=s)
            d = [steps.density(c, n) for c, n in (("melanin", m), ("hemoglobin", h), ("shading", s))]
            f = np.exp(-(d[0] * b[:, 0] + d[1] * b[:, 1] + d[2] * b[:, 2]))
            ref = edit_skin(prep.rgb, prep.skin, SOURCE, targets[ti], 0.1, basis=b, density_noise=prep.density_noise,
                            edits=e, max_gain=gain).image
            _close(a + f * w, ref)
            _close(cache.edit(b, targets[ti], edits=e, max_gain=gain), ref)
    # where edit runs edit_skin itself there are no parts
    assert cache.compose_parts(BASES[0], targets[0], max_gain=0.5) is None
    cache.close()
