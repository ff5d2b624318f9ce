"""A float32 preview (issue 17, item 5): SkinEditCache in float32 keeps its fast replica (the self-check's tolerance
for display, edit_cache.CHECK_TOLERANCE) and its previews stay within that tolerance of the float64 engine in linear
light, on real photos: the shipped astronaut portrait (white noise: the replica) and a face demosaiced bilinearly
from an ISO 1600-class Bayer mosaic (a noise model per frequency: the engine itself, in float32). The export is not
concerned: it is labrig.retouch.retouch in float64 (tests/app/test_api.py and test_demosaic_preview.py)."""

from __future__ import annotations

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

from labrig.analysis import edit_cache
from labrig.analysis.edit_cache import SkinEditCache
from labrig.analysis.skin_edit import Edits, edit_skin
from labrig.retouch import basis_matrix
from labrig.ui import photos

PIL = pytest.importorskip("PIL.Image")
TOL = edit_cache.CHECK_TOLERANCE[np.dtype(np.float32)]


@pytest.fixture(scope="module")
def demosaiced_png(tmp_path_factory):
    bench = load_bench("real_images")
    clean, _ = bench.tone_scene(1.8, np.random.default_rng(16), (480, 600))
    codes = bench.camera(clean, noise=True, sharpen=False, rng=np.random.default_rng(17), iso_gain=bench.HIGH_ISO_GAIN)
    path = tmp_path_factory.mktemp("demosaic32") / "iso1600.png"
    PIL.fromarray(codes).save(path)
    return str(path)


@pytest.fixture(scope="module")
def astronaut_state(astronaut):
    return _state(astronaut, photos.PIXEL_MM)


def _state(path: str, pixel_mm: float):
    from labrig.ui.app.state import AppState

    return AppState(path, source_psf=photos.SOURCE_PSF, pixel_mm=pixel_mm, log=lambda *a: None)


def _check(st, replica: bool) -> float:
    """The float32 cache's previews against the float64 engine (edit_skin, the export's code on the crop) over
    blur, sharpening, a JND edit and a turned basis; returns the largest error over full scale."""
    lv = st.levels[0]
    c = lv.crop
    ec = SkinEditCache(c.rgb, c.skin, st.source, lv.pixel_mm, density_noise=c.density_noise,
                       jpeg_noise=c.jpeg_noise, dtype=np.float32)
    bm, bh = np.asarray(st.ica_choice.melanin), np.asarray(st.ica_choice.hemoglobin)
    worst = 0.0
    try:
        for scale, ed, turn in ((2.0, None, 0.0), (0.5, None, 0.0), (2.0, Edits(hemoglobin=2.0, melanin=-1.0), 0.0),
                                (2.0, None, 0.02)):
            b = basis_matrix(st.choice(bm + turn * np.array([0.0, 1.0, -1.0]), bh))
            tgt = st.source.scaled(scale)
            got = ec.edit(b, tgt, edits=ed)
            assert got.dtype == np.float64 and np.all(np.isfinite(got))
            ref = edit_skin(c.rgb, c.skin, st.source, tgt, lv.pixel_mm, basis=b, density_noise=c.density_noise,
                            jpeg_noise=c.jpeg_noise, edits=ed).image
            err = float(np.max(np.abs(got - ref))) / float(np.max(np.abs(ref)))
            assert err <= TOL, (scale, ed, turn, err)
            worst = max(worst, err)
        assert ec.replica is replica  # the astronaut: the replica passed its check and stays on
    finally:
        ec.close()
    return worst


def test_float32_preview_of_the_astronaut_keeps_the_replica_within_the_display_tolerance(astronaut_state):
    worst = _check(astronaut_state, replica=True)
    assert worst > 1e-9  # float32 indeed (7.7e-7 measured), not a float64 path


def test_float32_preview_of_a_demosaiced_iso1600_face_is_within_the_display_tolerance(demosaiced_png):
    st = _state(demosaiced_png, 0.25)
    assert st.prep.jpeg_noise is not None and st.prep.jpeg_noise.kind == "demosaic"
    worst = _check(st, replica=False)  # a noise model per frequency: the engine's changes, in float32
    assert worst > 1e-9  # 1.1e-6 measured


def test_a_float32_replica_that_misses_the_display_tolerance_hands_over_to_the_engine(astronaut_state, monkeypatch):
    """The check still guards: with a tolerance no float32 path meets, the first change is the engine's and the
    replica is off from then on."""
    st = astronaut_state
    lv = st.levels[0]
    c = lv.crop
    monkeypatch.setitem(edit_cache.CHECK_TOLERANCE, np.dtype(np.float32), 1e-12)
    ec = SkinEditCache(c.rgb, c.skin, st.source, lv.pixel_mm, density_noise=c.density_noise, dtype=np.float32)
    try:
        b = basis_matrix(st.choice(np.asarray(st.ica_choice.melanin), np.asarray(st.ica_choice.hemoglobin)))
        ec.edit(b, st.source.scaled(2.0))
        assert ec.checked and not ec.replica
    finally:
        ec.close()
