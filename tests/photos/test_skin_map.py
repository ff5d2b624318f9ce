"""The skin map (analysis/skin.py) on shipped public-domain portraits, scored on hand-drawn regions
(labrig/ui/photos.py), and on synthetic skin of several tones over non-skin backgrounds."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN_RGB, DEFAULT_MELANIN_RGB
from labrig.analysis.skin import Face, chroma, estimate_white, skin_map
from labrig.errors import InputError
from labrig.imageio import read_image, srgb_to_linear
from labrig.ui import photos


def _photo(name):
    path = photos.photo_path(name)
    if path is None:
        pytest.skip(f"{photos.PHOTOS[name].package} (a dev dependency) is not installed")
    return read_image(path), photos.PHOTOS[name]


@pytest.mark.parametrize("name", sorted(photos.PHOTOS))
def test_portrait_skin_map_covers_the_drawn_face_and_none_of_the_drawn_non_skin(name):
    from labrig.faces import detect_faces
    from labrig.retouch import prepare

    img, photo = _photo(name)
    faces = detect_faces(img.rgb)
    assert len(faces) == 1
    prep = prepare(img.rgb, img.encoding, method="plain")
    on = prep.skin.weight > 0
    face = photos.region_mask(on.shape, photo.face, cut=photo.face_cut)
    not_skin = photos.region_mask(on.shape, boxes=photo.not_skin)
    assert prep.skin.model == "face"
    assert np.mean(on[face]) >= 0.9  # recall on the drawn face skin
    assert not np.any(on[not_skin])  # flag, backdrop, suit, helmet, uniform: never skin
    assert prep.skin.weight.dtype == np.float32 and 0 <= prep.skin.weight.min() and prep.skin.weight.max() == 1


def _tone_scene(melanin: float, rng: np.random.Generator):
    """An elliptical patch of skin (density model, default basis, textured) on blue, grey, green and white
    backgrounds: ground truth of where the skin is."""
    h, w = 160, 200
    yy, xx = np.mgrid[0:h, 0:w]
    skin = ((yy - 80) / 60.0) ** 2 + ((xx - 100) / 45.0) ** 2 <= 1.0
    bm, bh = np.asarray(DEFAULT_MELANIN_RGB), np.asarray(DEFAULT_HEMOGLOBIN_RGB)
    c_m = melanin * (1 + 0.1 * rng.standard_normal((h, w)))
    c_h = 0.5 * (1 + 0.2 * rng.standard_normal((h, w)))
    c_s = 0.15 + 0.1 * (xx / w)
    d = c_m[..., None] * bm + c_h[..., None] * bh + c_s[..., None]
    img = np.exp(-d)
    bg = np.zeros((h, w, 3))
    bg[:, : w // 4] = (0.05, 0.1, 0.5)  # blue
    bg[:, w // 4: w // 2] = (0.3, 0.3, 0.3)  # grey
    bg[:, w // 2: 3 * w // 4] = (0.1, 0.4, 0.1)  # green
    bg[:, 3 * w // 4:] = (0.9, 0.9, 0.9)  # white
    return np.where(skin[..., None], img, bg), skin


@pytest.mark.parametrize("melanin", [0.2, 0.8, 1.6, 2.4])  # light to dark skin
def test_generic_model_finds_every_skin_tone(melanin):
    rgb, truth = _tone_scene(melanin, np.random.default_rng(int(melanin * 10)))
    from labrig.analysis.photo_noise import srgb8_density_noise

    sm = skin_map(rgb, rel_noise=srgb8_density_noise(rgb, 1.0), white=np.ones(3))
    on = sm.weight > 0
    recall = np.mean(on[truth])
    precision = np.mean(truth[on]) if on.any() else 0.0
    assert sm.model == "generic"
    assert recall >= 0.85, f"melanin {melanin}: recall {recall:.2f}"
    assert precision >= 0.98, f"melanin {melanin}: precision {precision:.2f}"


def test_face_model_follows_the_face_not_the_generic_box():
    """A face box seeds the colour model: skin of the face's own chroma is found, a differently tinted
    skin-like patch elsewhere (inside the generic box) is not."""
    rgb, truth = _tone_scene(0.8, np.random.default_rng(5))
    other = rgb.copy()
    other[120:150, 160:195] = srgb_to_linear(np.array([205, 150, 110]) / 255.0)  # tan cardboard, in Chai-Ngan
    y, cb, cr = chroma(other[120:150, 160:195])
    assert 133 <= cr.mean() <= 173 and 77 <= cb.mean() <= 127
    face = Face(55, 20, 90, 120)
    sm = skin_map(other, faces=[face], white=np.ones(3))
    assert sm.model == "face"
    assert np.mean(sm.weight[truth] > 0) >= 0.85
    assert not np.any(sm.weight[120:150, 160:195] > 0)


def test_dark_and_saturated_pixels_are_excluded_and_counted():
    rgb, truth = _tone_scene(0.8, np.random.default_rng(6))
    rgb[70:80, 90:110] = 1e-4  # black inside the skin
    rgb[90:95, 90:110] = 1.0  # clipped highlight
    from labrig.analysis.photo_noise import srgb8_density_noise

    sm = skin_map(rgb, rel_noise=srgb8_density_noise(rgb, 1.0), white=np.ones(3))
    assert not np.any(sm.weight[70:80, 90:110] > 0) and not np.any(sm.weight[90:95, 90:110] > 0)
    assert sm.n_dark >= 200 and sm.n_saturated >= 100


def test_white_estimate_and_bad_input():
    rgb, _ = _tone_scene(0.8, np.random.default_rng(7))
    w = estimate_white(rgb)
    np.testing.assert_allclose(w, 0.9, rtol=0.02)  # the white quarter of the frame
    with pytest.raises(InputError, match="colour image"):
        skin_map(np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="positive"):
        estimate_white(np.zeros((10, 10, 3)))
