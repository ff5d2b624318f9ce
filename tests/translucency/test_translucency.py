"""Component-aware translucency control: identity, round trips, the paper's claim, JND edits, PSF specs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrig.analysis import deconvolution as D
from labrig.analysis import translucency as T
from labrig.errors import InputError

P = 0.05


@pytest.fixture
def skin(scenes):
    src = T.parse_psf_spec(scenes.SKIN1)
    maps = scenes.latent_maps((120, 150), np.random.default_rng(11))
    return src, maps, scenes.render(maps, src, P)


def test_identity_is_exact_and_skips_every_channel(skin):
    src, _, dif = skin
    spec = np.full(dif.shape, 0.05)
    for sep in (T.separate_with_basis(dif), None):
        res = T.change_translucency(dif, spec, sep, src, src, P)
        np.testing.assert_allclose(res.diffuse, dif, rtol=1e-12)
        np.testing.assert_allclose(res.image - res.diffuse, spec, rtol=1e-12)  # specular added back as is
        assert all(f.skipped for fl in res.filters.values() for f in fl)


def test_component_round_trip_noise_free(scenes):
    # The component model is closed under a PSF change when all channels share the PSF: then the separation of
    # the changed image is the changed components. Stated tolerance: 2e-3 relative rms for K = 2 (measured 1e-4
    # for the dipole, 1e-3 for a Gaussian).
    rng = np.random.default_rng(12)
    maps = scenes.latent_maps((120, 150), rng)
    for text in ("dipole:n=1.4:mua=0.17:musp=0.88", "gaussian:sigma_mm=0.2"):
        src = T.parse_psf_spec(text)
        dif = scenes.render(maps, src, P)
        tgt = src.scaled(2.0)
        r1 = T.change_translucency(dif, None, T.separate_with_basis(dif), src, tgt, P, noise=0.0)
        r2 = T.change_translucency(r1.diffuse, None, T.separate_with_basis(r1.diffuse), tgt, src, P, noise=0.0)
        assert scenes.rel_rms(r2.diffuse, dif) < 2e-3, text
        assert scenes.rel_rms(r1.diffuse, dif) > 1e-2  # the change itself is not negligible


def test_plain_round_trip_noise_free_skin_psf(scenes):
    # Per-channel dipole (Skin1), consistent plain-model data; stated tolerance 1e-2 relative rms for K = 1.5.
    rng = np.random.default_rng(13)
    latent = np.exp(-np.stack(scenes.latent_maps((120, 150), rng)[:3], axis=-1) @ T.B_DEFAULT.T)
    src = T.parse_psf_spec(scenes.SKIN1)
    dif = scenes.render_plain(latent, src, P)
    tgt = src.scaled(1.5)
    r1 = T.change_translucency(dif, None, None, src, tgt, P, noise=0.0)
    r2 = T.change_translucency(r1.diffuse, None, None, tgt, src, P, noise=0.0)
    assert scenes.rel_rms(r2.diffuse, dif) < 1e-2


def test_components_beat_plain_and_rgb_blur_against_ground_truth(skin, scenes):
    # The paper's claim on a scene rendered with the component model: the truth is the same skin with the
    # target PSF; the component method recovers it better than the plain method and than plain RGB blurring.
    src, maps, dif = skin
    tgt = src.scaled(1.6)
    truth = scenes.render(maps, tgt, P)
    comp = T.change_translucency(dif, None, T.separate_with_basis(dif), src, tgt, P, noise=0.0).diffuse
    plain = T.change_translucency(dif, None, None, src, tgt, P, noise=0.0).diffuse
    ratio = [T.as_transfers(tgt)[k] for k in range(3)]
    blur = T.plain_rgb_blur(dif, ratio, P)
    e_c, e_p, e_b = (scenes.rel_rms(x, truth) for x in (comp, plain, blur))
    assert e_c < 0.5 * e_p and e_c < 0.5 * e_b, (e_c, e_p, e_b)


def test_mask_changes_only_the_region_and_tolerates_nan_outside(skin):
    src, _, dif = skin
    d = dif.copy()
    d[:5, :5] = np.nan
    mask = np.zeros(d.shape[:2], bool)
    mask[30:90, 40:120] = True
    sep = T.Components(*(np.nan_to_num(m) for m in (T.separate_with_basis(np.nan_to_num(d, nan=0.5)).melanin,
                                                      T.separate_with_basis(np.nan_to_num(d, nan=0.5)).hemoglobin,
                                                      T.separate_with_basis(np.nan_to_num(d, nan=0.5)).shading)),
                       T.B_DEFAULT)
    res = T.change_translucency(d, None, sep, src, src.scaled(1.5), P, mask=mask)
    assert res.report["n_nonfinite_outside_mask"] == 25
    assert np.all(np.isfinite(res.diffuse[mask]))
    np.testing.assert_array_equal(res.diffuse[~mask][5 * 5:], d[~mask][5 * 5:])
    assert not np.allclose(res.diffuse[mask], d[mask])


def test_jnd_neutral_shading_closed_form():
    # For a neutral grey Y, a shading step t scales Y by e^-t; a* = b* = 0, so Delta E = Delta L* =
    # 116 Y^(1/3) (1 - e^(-t/3)) (CIE 1976 L*, Y > (6/29)^3)  =>  t = -3 ln(1 - 1/(116 Y^(1/3))).
    y = 0.18
    t = T.jnd_density((1, 1, 1), (y, y, y))
    assert t == pytest.approx(-3 * math.log(1 - 1 / (116 * y ** (1 / 3))), rel=1e-3)  # sRGB matrix rounding


def test_jnd_edit_moves_mean_colour_by_one_delta_e(skin):
    src, _, dif = skin
    sep = T.separate_with_basis(dif)
    for kw, rel in (({"melanin": 1.0}, 1e-6), ({"hemoglobin": -1.0}, 1e-6), ({"shading": 2.0}, 0.03)):
        res = T.change_translucency(dif, None, sep, src, src, P, edits=T.Edits(**kw))
        lab = T.srgb_to_lab(np.array([dif.reshape(-1, 3).mean(0), res.diffuse.reshape(-1, 3).mean(0)]))
        # one JND is exactly Delta E 1 at the mean colour; n JNDs are n equal density steps (~n Delta E)
        assert np.linalg.norm(lab[1] - lab[0]) == pytest.approx(abs(next(iter(kw.values()))), rel=rel)
    res = T.change_translucency(dif, None, sep, src, src, P, edits=T.Edits(melanin=1.0))
    assert np.all(res.diffuse[..., 2] < dif[..., 2])  # more melanin: darker, most in blue (b_M blue largest)


def test_psf_spec_parse_print_scale():
    spec = T.parse_psf_spec("dipole:n=1.4:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01")
    assert spec.theta[1] == (0.17, 0.88) and dict(spec.settings) == {"n": 1.4}
    assert T.parse_psf_spec(spec.to_text()) == spec
    k = 1.7
    big = spec.scaled(k)
    f = np.linspace(0, 5, 50)
    for h, hk in zip(spec.transfers(), big.transfers(), strict=True):
        np.testing.assert_allclose(hk(f), h(k * f), rtol=1e-6, atol=1e-12)  # lengths x K <=> H'(f) = H(K f)
    nd = T.PSFSpec.from_mapping({"model": "normalized_diffusion",
                                 "channels": {c: {"params": {"A": {"median": 0.5}, "ell_mm": {"median": 0.3}}}
                                              for c in "RGB"}})
    assert nd.theta == ((0.5, 0.3),) * 3
    assert nd.scaled(2.0).theta == ((0.5, 0.6),) * 3


@pytest.mark.parametrize("text", ["", "nosuchmodel:a=1", "dipole:mua=0.1,0.2:musp=1,1,1", "dipole:mua=x:musp=1",
                                  "dipole:musp=1"])
def test_bad_psf_spec_raises_naming_psf(text):
    with pytest.raises(InputError, match="psf"):
        T.parse_psf_spec(text)


def test_plain_rgb_blur_is_per_channel_convolution(skin):
    src, _, dif = skin
    out = T.plain_rgb_blur(dif, src, P)
    for k in range(3):
        ref = D.change_psf(dif[..., k], [None], [src.transfers()[k]], P)[0][0]
        np.testing.assert_allclose(out[..., k], ref, rtol=1e-12)


def test_edits_without_separation_refused(skin):
    src, _, dif = skin
    with pytest.raises(InputError, match="edits"):
        T.change_translucency(dif, None, None, src, src, P, edits=T.Edits(melanin=1))


def test_jnd_meets_its_definition_in_an_independent_lab():
    # jnd_density is labrig.analysis.separation's (one definition); the step it returns must move the colour
    # by exactly delta_e in this module's own sRGB -> CIELAB code, for pigment vectors, shading and both signs.
    sep = pytest.importorskip("labrig.analysis.separation")
    ref = np.asarray(sep.DEFAULT_SKIN_RGB, dtype=float)
    for vec in (sep.DEFAULT_MELANIN, sep.DEFAULT_HEMOGLOBIN, np.ones(3), -np.asarray(sep.DEFAULT_MELANIN)):
        for de in (1.0, 2.3):
            t = T.jnd_density(vec, ref, delta_e=de)
            moved = np.linalg.norm(T.srgb_to_lab(ref * np.exp(-t * np.asarray(vec))) - T.srgb_to_lab(ref))
            assert moved == pytest.approx(de, rel=1e-3)
    with pytest.raises(InputError, match="reference_rgb"):
        T.jnd_density((1, 1, 1), (0.5, 0.0, 0.5))
