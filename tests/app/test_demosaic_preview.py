"""Issue 16, item 4, in the app: a photo demosaiced bilinearly from a noisy Bayer mosaic (ISO 1600-class noise, 8-bit
PNG, no JPEG model) is prepared by the app's state as ``labrig translucency`` prepares it: the mosaic found and its
noise per frequency (analysis/photo_noise.py eq. 2, ``kind`` "demosaic") regularizes the export, the full level's
preview and, carried through the block mean, the reduced level's; the export and the CLI give the same file."""

from __future__ import annotations

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

from labrig.ui import photos
from labrig.ui.app.state import level_jpeg_noise

PIL = pytest.importorskip("PIL.Image")
PIXEL_MM = 0.25  # the tone scene's face is 480 x 600 px: 120 x 150 mm at this scale


@pytest.fixture(scope="module")
def demosaiced_png(tmp_path_factory):
    bench = load_bench("real_images")
    clean, _ = bench.tone_scene(1.8, np.random.default_rng(16), (480, 600))
    codes = bench.camera(clean, noise=True, sharpen=False, rng=np.random.default_rng(17), iso_gain=bench.HIGH_ISO_GAIN)
    path = tmp_path_factory.mktemp("demosaic") / "iso1600.png"
    PIL.fromarray(codes).save(path)
    return path


@pytest.fixture(scope="module")
def state(demosaiced_png):
    from labrig.ui.app.state import AppState

    return AppState(str(demosaiced_png), source_psf=photos.SOURCE_PSF, pixel_mm=PIXEL_MM, log=lambda *a: None)


def test_the_apps_state_takes_the_demosaic_model_at_every_level(state):
    jn = state.prep.jpeg_noise
    assert jn is not None and jn.kind == "demosaic" and not jn.subsampled
    assert any("Bayer mosaic" in n for n in state.prep.notes)
    assert [lv.factor for lv in state.levels] == [1, 2]
    assert state.levels[0].crop.jpeg_noise is jn
    lv1 = state.levels[1].crop.jpeg_noise
    assert lv1 == level_jpeg_noise(jn, 2) and lv1 is not None and lv1.kind == "demosaic"


def test_the_full_levels_preview_is_the_export_and_not_the_white_levels(state):
    from labrig.analysis.skin_edit import edit_skin
    from labrig.retouch import basis_matrix
    from labrig.ui.app.state import EditSettings

    st = state
    bm, bh = np.asarray(st.ica_choice.melanin), np.asarray(st.ica_choice.hemoglobin)
    e = EditSettings(scale=0.5)  # sharpening: where the regularization acts
    prev = st.preview(0, bm, bh, e)
    r0, r1, c0, c1 = st.levels[0].box
    ref = st.export_array(bm, bh, e)[r0:r1, c0:c1]
    assert float(np.max(np.abs(prev - ref))) <= 1e-12 * float(np.max(np.abs(ref)))
    c = st.levels[0].crop
    white = edit_skin(c.rgb, c.skin, st.source, st.target(e), st.pixel_mm, basis=basis_matrix(st.choice(bm, bh)),
                      density_noise=c.density_noise, edits=e.edits(), max_gain=e.max_gain).image
    assert float(np.max(np.abs(white - prev))) > 1e-3  # the model is what regularizes
    st.preview(1, bm, bh, e)
    ed = st.levels[1].editor
    assert ed is not None and ed.jpeg_noise is st.levels[1].crop.jpeg_noise


def test_the_apps_export_of_a_demosaiced_photo_is_the_clis(state, tmp_path):
    import cv2

    from labrig.ui.app.server import AppServer
    from labrig.ui.cli import main

    st = state
    basis = {"melanin": [float(v) for v in st.ica_choice.melanin],
             "hemoglobin": [float(v) for v in st.ica_choice.hemoglobin]}
    out = AppServer(st, out_dir=str(tmp_path)).post_export({"basis": basis, "edit": {"scale": 0.5}, "name": "dx.png"})
    cmd = list(out["command"][2:])
    cli_out = str(tmp_path / "cli.png")
    cmd[cmd.index("-o") + 1] = cli_out
    assert main(["translucency", *cmd]) == 0
    a, b = cv2.imread(out["output"], cv2.IMREAD_UNCHANGED), cv2.imread(cli_out, cv2.IMREAD_UNCHANGED)
    assert a.shape == (480, 600, 3)
    np.testing.assert_array_equal(a, b)
