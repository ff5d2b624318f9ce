"""Pigment separation on synthetic skin with known basis and maps (density model of docs/physics.md §2)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from labrig.analysis import separation as sep
from labrig.errors import InputError
from labrig.region_mask import MaskRegion

TRUE_B = sep.basis_matrix(sep.DEFAULT_MELANIN, sep.DEFAULT_HEMOGLOBIN)
BIAS = np.array([0.05, 0.10, 0.02])


def texture(kind: str, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Independent, non-Gaussian pigment maps, scaled to a density spread of about 0.1 neper."""
    if kind == "laplace":
        return 0.3 + 0.07 * rng.laplace(size=shape)
    if kind == "uniform":
        return 0.3 + 0.17 * rng.uniform(-1.0, 1.0, shape)
    if kind == "blobs":  # sparse spots on 21 % of the skin: strongly skewed, excess kurtosis about 0
        f = gaussian_filter(rng.normal(size=shape), 2.0, mode="wrap")
        spots = (f > np.quantile(f, 0.79)).astype(float)
        return 0.2 + 0.25 * gaussian_filter(spots, 0.7, mode="wrap")
    if kind == "gauss":
        return 0.3 + 0.1 * rng.normal(size=shape)
    raise ValueError(kind)


def shading(shape: tuple[int, int], amplitude: float) -> np.ndarray:
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    r2 = ((yy - shape[0] / 2) ** 2 + (xx - shape[1] / 2) ** 2) / (shape[0] / 2) ** 2
    return 0.2 + amplitude * (r2 + 0.3 * np.sin(xx / 23.0))  # a curved, wavy surface lit from the front


def skin(seed: int, kinds=("laplace", "uniform"), *, shape=(256, 256), shade=0.05, noise=0.001):
    rng = np.random.default_rng(seed)
    cm, ch = texture(kinds[0], rng, shape), texture(kinds[1], rng, shape)
    cs = shading(shape, shade)
    d = np.stack([cm, ch, cs], -1) @ TRUE_B.T + BIAS + rng.normal(0.0, noise, shape + (3,))
    return d, cm, ch, cs


def basis_error_deg(B: np.ndarray) -> float:
    return max(sep._angle_deg(B[:, 0], TRUE_B[:, 0]), sep._angle_deg(B[:, 1], TRUE_B[:, 1]))


def corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def fastica_basis(d: np.ndarray, seed: int) -> np.ndarray:
    """Reference: plain symmetric FastICA (tanh, random start; Hyvarinen 1999) in place of the angle search.

    Same projection, whitening and lift as labrig's, so any difference comes from the ICA step alone.
    """
    x = d.reshape(-1, 3)
    xc = x - x.mean(axis=0)
    y = xc @ sep._E
    lam, U = np.linalg.eigh(np.cov(y, rowvar=False))
    Wh = (U / np.sqrt(lam)).T
    z = y @ Wh.T
    rng = np.random.default_rng(seed)

    def sym(w):
        u, _, vt = np.linalg.svd(w)
        return u @ vt

    W = sym(rng.normal(size=(2, 2)))
    for _ in range(200):
        g = np.tanh(z @ W.T)
        Wn = sym((g.T @ z) / len(z) - (1 - g**2).mean(axis=0)[:, None] * W)
        done = np.max(np.abs(np.abs(np.diag(Wn @ W.T)) - 1)) < 1e-4
        W = Wn
        if done:
            break
    A = np.linalg.inv(W @ Wh)
    alpha = sep._grey_on_chroma((d[:, 2:] - d[:, :-2]).reshape(-1, 3))
    bs = [sep._unit_positive(sep._E @ A[:, k] + (alpha @ A[:, k]) * np.ones(3)) for k in range(2)]
    im = int(np.argmax([b[2] - b[1] for b in bs]))
    return np.column_stack([bs[im], bs[1 - im], np.ones(3)])


def check_recovery(kinds, seeds, **kw):
    errs, worst = [], 1.0
    for seed in seeds:
        d, cm, ch, _ = skin(seed, kinds, **kw)
        res = sep.separate(d)
        errs.append(basis_error_deg(res.B))
        worst = min(worst, corr(res.melanin, cm), corr(res.hemoglobin, ch))
        assert res.score is not None and np.isfinite(res.score)
        assert np.all(np.isfinite(res.components))
    assert max(errs) < 1.0, errs
    assert worst > 0.99, worst
    return errs


@pytest.mark.parametrize("kinds", [("laplace", "uniform"), ("blobs", "blobs"), ("uniform", "laplace")])
def test_recovers_basis_and_maps_few_seeds(kinds):
    check_recovery(kinds, range(2))


@pytest.mark.slow
@pytest.mark.parametrize("kinds", [("laplace", "uniform"), ("blobs", "laplace")])
def test_recovers_basis_and_maps_twenty_seeds(kinds):
    check_recovery(kinds, range(20))  # ("blobs", "blobs") over 20 seeds: test_succeeds_where_plain_fastica_fails


@pytest.mark.slow
def test_succeeds_where_plain_fastica_fails():
    fast_fail, ours = 0, []
    for seed in range(20):
        d, cm, ch, _ = skin(seed, ("blobs", "blobs"))
        fast_fail += basis_error_deg(fastica_basis(d, seed)) > 1.0
        res = sep.separate(d)
        ours.append(basis_error_deg(res.B))
        assert corr(res.melanin, cm) > 0.99 and corr(res.hemoglobin, ch) > 0.99
    assert fast_fail >= 3, fast_fail  # the reference really fails on this data
    assert max(ours) < 1.0, ours


def test_fastica_reference_works_on_easy_data():
    # The reference is a correct FastICA: on Laplacian/uniform skin it finds the basis too.
    d, _, _, _ = skin(0, ("laplace", "uniform"))
    assert basis_error_deg(fastica_basis(d, 0)) < 1.0


@pytest.mark.parametrize("seed", [0, 1])
def test_strong_shading_does_not_leak(seed):
    d, cm, ch, cs = skin(seed, ("blobs", "laplace"), shade=1.5)
    res = sep.separate(d)
    assert basis_error_deg(res.B) < 1.0
    assert corr(res.melanin, cm) > 0.99 and corr(res.hemoglobin, ch) > 0.99
    # The same skin without shading gives the same pigment maps: nothing of c_S reaches them.
    d0 = d - (cs - cs.mean())[..., None]
    res0 = sep.separate(d0, basis=(res.B[:, 0], res.B[:, 1]))
    assert np.allclose(res.melanin, res0.melanin, atol=1e-5) and np.allclose(res.hemoglobin, res0.hemoglobin,
                                                                             atol=1e-5)
    # Shading is in the third map, up to a constant and the (1,1,1) part of the pigment vectors.
    resid = res.shading - cs
    fit = np.linalg.lstsq(np.stack([cm.ravel(), ch.ravel(), np.ones(cm.size)], 1), resid.ravel(), rcond=None)
    assert np.std(resid.ravel() - np.stack([cm.ravel(), ch.ravel(), np.ones(cm.size)], 1) @ fit[0]) < 0.01


def test_paper_pca_plane_fails_under_strong_shading_but_gradient_does_not():
    for shade in (0.3, 1.5):
        d, _, _, _ = skin(3, ("laplace", "uniform"), shade=shade)
        grad = sep.separate(d, plane="gradient", tiles=(1,))
        assert basis_error_deg(grad.B) < 1.0
        try:
            pca = sep.separate(d, plane="pca", tiles=(1,))
        except InputError as err:  # shading dominates the PCA plane: refused, with advice
            assert "gradient" in str(err)
            continue
        assert basis_error_deg(pca.B) > 1.0 and pca.diagnostics["plane_tilt_deg"] > 1.0  # score says so
    # On shadow-free skin all three plane methods agree (PCA is the paper's procedure).
    d, _, _, _ = skin(3, ("laplace", "uniform"), shade=0.0)
    Bs = [sep.separate(d, plane=p, tiles=(1,)).B for p in sep.PLANES]
    assert max(basis_error_deg(B) for B in Bs) < 1.0


def lesion_skin() -> np.ndarray:
    """Skin whose right third breaks the model: the pigments vary together there (a lesion, say), not
    independent, so ICA is biased on it (240 x 480 densities)."""
    d, _, _, _ = skin(4, ("laplace", "uniform"), shape=(240, 480))
    rng = np.random.default_rng(5)
    cm2 = texture("laplace", rng, (240, 160))
    ch2 = 0.3 + 0.8 * (cm2 - 0.3) + 0.5 * (texture("uniform", rng, (240, 160)) - 0.3)
    d[:, 320:] = np.stack([cm2, ch2, np.full_like(cm2, 0.2)], -1) @ TRUE_B.T + BIAS
    return d


def test_region_search_avoids_skin_that_breaks_the_model():
    d = lesion_skin()
    whole = sep.separate(d, region=(slice(None), slice(None)))
    res = sep.separate(d)
    assert res.region.c1 <= 330, res.region
    assert basis_error_deg(res.B) < 1.0 < basis_error_deg(whole.B)
    assert res.score < whole.score  # the score sees the damage
    assert len(res.diagnostics["candidates"]) == 14


def test_deterministic_and_seed_insensitive():
    d, _, _, _ = skin(6, ("blobs", "uniform"))
    a, b = sep.separate(d), sep.separate(d)
    assert np.array_equal(a.B, b.B) and np.array_equal(a.components, b.components)
    c = sep.separate(d, rng=123)  # other subsamples: a different estimate, within what the scores claim
    spread = max(sep._angle_deg(a.B[:, 0], c.B[:, 0]), sep._angle_deg(a.B[:, 1], c.B[:, 1]))
    assert 0 < spread < 2.0 * np.hypot(a.score, c.score), (spread, a.score, c.score)


def test_melanin_identified_by_colour_signature():
    d, cm, ch, _ = skin(7, ("uniform", "laplace"))
    res = sep.separate(d)
    bm, bh = res.B[:, 0], res.B[:, 1]
    assert bm[2] > bm[1] and bh[1] > bh[2] and res.diagnostics["identification_margin"] > 0
    assert corr(res.melanin, cm) > 0.99  # not swapped


def test_user_basis_mask_and_bias():
    rng = np.random.default_rng(8)
    c = np.stack([rng.laplace(size=(32, 40)), rng.uniform(size=(32, 40)), rng.normal(size=(32, 40))], -1)
    d = c @ TRUE_B.T + BIAS
    d[3, 4, 1] = np.nan
    mask = np.ones((32, 40), bool)
    mask[0, :] = False
    res = sep.separate(d, mask=mask, basis=(sep.DEFAULT_MELANIN, sep.DEFAULT_HEMOGLOBIN), bias=BIAS,
                       dtype=np.float64)
    assert res.score is None and res.region is None
    assert not res.valid[3, 4] and not res.valid[0].any() and res.valid.sum() == 32 * 40 - 40 - 1
    assert np.allclose(res.components[res.valid], c[res.valid])
    assert np.all(res.components[~res.valid] == 0) and np.all(np.isfinite(res.components))
    assert np.allclose(sep.recombine(res.components, res.B, bias=BIAS)[res.valid], d[res.valid])


def test_float32_apply_error_is_small():
    d, _, _, _ = skin(9, ("laplace", "uniform"), shape=(64, 64))
    c64 = sep.apply_basis(d, TRUE_B, dtype=np.float64)
    c32 = sep.apply_basis(d.astype(np.float32), TRUE_B)
    assert c32.dtype == np.float32 and np.max(np.abs(c32 - c64)) < 1e-5


def test_bad_inputs_raise_named_errors():
    with pytest.raises(InputError, match="d"):
        sep.separate(np.zeros((4, 4)))
    with pytest.raises(InputError, match="mask"):
        sep.separate(np.zeros((4, 4, 3)), mask=np.zeros((4, 4), bool))
    small = np.zeros((40, 40), bool)
    small[:5, :10] = True
    with pytest.raises(InputError, match="region"):  # too few pixels for any region
        sep.separate(np.random.default_rng(0).normal(size=(40, 40, 3)), mask=small)
    with pytest.raises(InputError, match="plane"):
        sep.separate(np.zeros((4, 4, 3)), plane="ransac")
    with pytest.raises(InputError, match="basis"):
        sep.basis_matrix([1, 1, 1], [1, 2, 3]) @ np.zeros(3)  # coplanar with (1,1,1)


def test_jnd_definition_limits_and_constants():
    # Neutral grey base, shading (1,1,1): Delta E*ab = Delta L* = 116 (Y^(1/3) - (Y e^-c)^(1/3)) (CIE 15),
    # so one JND is c = -3 ln(1 - 1/(116 Y^(1/3))): a closed form to check the bisection against.
    Y = 0.18
    expect = -3.0 * np.log(1.0 - 1.0 / (116.0 * Y ** (1 / 3)))
    assert sep.jnd_density(np.ones(3), base_rgb=np.full(3, Y)) == pytest.approx(expect, rel=1e-3)
    # Second method: linearized colour difference from a finite-difference Jacobian of Lab.
    for name, v in (("melanin", sep.DEFAULT_MELANIN), ("hemoglobin", sep.DEFAULT_HEMOGLOBIN)):
        h = 1e-6
        slope = np.linalg.norm(sep._lab(sep.DEFAULT_SKIN_RGB * np.exp(-h * v)) - sep._lab(sep.DEFAULT_SKIN_RGB)) / h
        assert sep.DENSITY_PER_JND[name] == pytest.approx(1.0 / slope, rel=0.02)
    assert set(sep.DENSITY_PER_JND) == {"melanin", "hemoglobin", "shading"}
    assert sep.jnd_density(sep.DEFAULT_MELANIN, delta_e=2.3) > sep.DENSITY_PER_JND["melanin"]


def test_robust_contrast_constants_by_quadrature():
    # k_i = 1 / (2 Var[G_i orthogonalized against 1, x, x^2]) under a standard Gaussian (Hyvarinen 1998):
    # computed here by Gauss-Hermite quadrature, independently of the closed forms in the module.
    x, w = np.polynomial.hermite_e.hermegauss(80)
    w = w / w.sum()

    def residual_var(g, basis):
        P = np.stack(basis, 1)
        coef = np.linalg.solve(P.T @ (P * w[:, None]), P.T @ (w * g))
        r = g - P @ coef
        return float(w @ r**2)

    g1, g2 = x * np.exp(-x**2 / 2), np.exp(-x**2 / 2)
    assert sep._K1 == pytest.approx(1 / (2 * residual_var(g1, [np.ones_like(x), x, x**2])), rel=1e-9)
    assert sep._K2 == pytest.approx(1 / (2 * residual_var(g2, [np.ones_like(x), x, x**2])), rel=1e-9)
    # The contrast vanishes for Gaussian data and not for uniform data (a limit of the approximation).
    rng = np.random.default_rng(0)
    gauss = rng.normal(size=(200000, 2))
    unif = rng.uniform(-np.sqrt(3), np.sqrt(3), (200000, 2))
    assert sep._contrast_robust(np.array([0.3]), gauss)[0] < 1e-3 < sep._contrast_robust(np.array([0.0]), unif)[0]


def smooth_skin(seed: int, shape=(256, 256), scale=6.0) -> np.ndarray:
    """Skin whose maps vary smoothly (correlated over ~``scale`` pixels, like hemoglobin under a lens):
    log-normal hemoglobin, melanin spots of a smooth field's top fifth."""
    rng = np.random.default_rng(seed)
    f = gaussian_filter(rng.normal(size=shape), scale, mode="wrap")
    ch = 0.3 * np.exp(0.5 * f / f.std() - 0.125)
    g = gaussian_filter(rng.normal(size=shape), 0.6 * scale, mode="wrap")
    cm = 0.2 + 0.25 * gaussian_filter((g > np.quantile(g, 0.79)).astype(float), 1.5, mode="wrap")
    return np.stack([cm, ch, shading(shape, 0.05)], -1) @ TRUE_B.T + BIAS + rng.normal(0, 0.001, shape + (3,))


def test_score_sees_smooth_texture_that_a_pixel_bootstrap_misses():
    # Ten seeds of smooth skin: the basis error comes from the few independent texture patches in the frame,
    # which resampling single pixels cannot see; resampling blocks can.
    err, score, block, single, regions = [], [], [], [], set()
    for seed in range(10):
        d = smooth_skin(seed)
        res, pix = sep.separate(d), sep.separate(d, bootstrap_blocks=0)
        err.append(basis_error_deg(res.B))
        score.append(res.score)
        block.append(res.diagnostics["bootstrap_deg"])
        single.append(pix.diagnostics["bootstrap_deg"])
        regions.add(res.region)
    rms = [float(np.sqrt(np.mean(np.square(v)))) for v in (err, score, block, single)]
    assert 0.7 < rms[1] / rms[0] < 1.5, rms  # the score is the RMS error it claims to be
    assert rms[2] > 0.5 * rms[0] and rms[3] < 0.25 * rms[0], rms  # single pixels read it 4x low
    assert regions == {sep.Region(0, 256, 0, 256)}  # homogeneous skin is analysed whole


def test_outlier_pixels_do_not_turn_the_basis():
    # 0.5 % of pixels with random dark specks (hair, dirt): far from the skin colours in every direction.
    d, cm, ch, _ = skin(10, ("laplace", "uniform"))
    rng = np.random.default_rng(11)
    flat = d.reshape(-1, 3)
    idx = rng.choice(flat.shape[0], flat.shape[0] // 200, replace=False)
    flat[idx] += rng.uniform(0.5, 2.0, (idx.size, 3)) * rng.uniform(0.0, 1.0, (idx.size, 3))
    res = sep.separate(d)
    assert basis_error_deg(res.B) < 1.0 and res.diagnostics["trimmed_fraction"] > 0.003
    keep = np.ones(cm.size, bool)
    keep[idx] = False
    assert corr(res.melanin.ravel()[keep], cm.ravel()[keep]) > 0.99
    raw = sep.separate(d, trim_sigma=None, tiles=(1,))
    assert basis_error_deg(raw.B) > 3.0  # without the rejection the specks dominate the statistics


def test_density_noise_recovers_a_known_noise_covariance():
    """White noise with correlated channels over a signal smooth across pixels (texture 4 px wide)."""
    rng = np.random.default_rng(3)
    smooth = np.stack([gaussian_filter(rng.normal(size=(300, 300)), 4.0) for _ in range(3)], -1)  # sd 0.07
    L = np.array([[0.02, 0.0, 0.0], [0.006, 0.012, 0.0], [0.004, 0.003, 0.03]])  # noise = L L^T
    d = smooth + rng.normal(size=smooth.shape) @ L.T
    est = sep.density_noise(d)
    truth = L @ L.T
    assert np.allclose(est, truth, atol=0.05 * truth.max()), (est, truth)
    np.testing.assert_allclose(np.diag(est), np.diag(truth), rtol=0.05)
    mask = np.ones(d.shape[:2], bool)
    mask[:, 150:] = False  # half the image: the same noise
    np.testing.assert_allclose(np.diag(sep.density_noise(d, mask)), np.diag(truth), rtol=0.06)
    assert np.allclose(sep.density_noise(smooth), 0.0, atol=0.02 * truth.max())  # no noise: (almost) none
    with pytest.raises(InputError, match="d"):
        sep.density_noise(np.zeros((2, 5, 3)))


@pytest.mark.parametrize("seed", range(3))
def test_sensor_noise_of_a_few_percent_does_not_turn_the_basis(seed):
    """2-3 % density noise (40 % of the colour variance along its worst direction) turns the noise-blind
    estimate by about 25 degrees; corrected for the estimated noise it stays within a degree."""
    d, cm, ch, _ = skin(seed, ("blobs", "blobs"), noise=0.0)
    d = d + np.random.default_rng(100 + seed).normal(size=d.shape) * np.array([0.02, 0.014, 0.03])
    corrected = sep.separate(d)
    assert corrected.diagnostics["noise_corrected"] and 0.2 < corrected.diagnostics["noise_fraction"] < 0.5
    assert basis_error_deg(corrected.B) < 1.0
    blind = sep.separate(d, noise=None)
    assert basis_error_deg(blind.B) > 10.0
    given = sep.separate(d, noise=np.diag(np.array([0.02, 0.014, 0.03]) ** 2))
    assert basis_error_deg(given.B) < 1.0
    with pytest.raises(InputError, match="noise"):
        sep.separate(d, noise="loud")


@pytest.mark.parametrize("pattern", ["RGGB", "GRBG"])
def test_density_noise_of_centred_superpixels(pattern):
    """Noise that was white in the mosaic is correlated between neighbours once R and B are centred
    (:func:`bayer.centre_binned`); given the centring filters, the estimate matches the covariance of
    the centred noise itself (measured on the noise alone), where the white formula is 20-30 % low."""
    from labrig.analysis import bayer

    rng = np.random.default_rng(5)
    smooth = np.stack([gaussian_filter(rng.normal(size=(300, 300)), 4.0) for _ in range(3)], -1)
    white = rng.normal(size=smooth.shape) * np.array([0.02, 0.012, 0.03])
    d, _ = bayer.centre_binned(smooth + white, pattern)
    noise_only, _ = bayer.centre_binned(white, pattern)
    truth = np.cov(noise_only[8:-8, 8:-8].reshape(-1, 3), rowvar=False)
    filters = bayer.centring_filters(pattern)
    est = sep.density_noise(d, filters=filters)
    np.testing.assert_allclose(np.diag(est), np.diag(truth), rtol=0.05)
    assert np.abs(est - truth).max() < 0.05 * truth.max()
    naive = sep.density_noise(d)
    assert np.all(np.diag(naive)[[0, 2]] < 0.85 * np.diag(truth)[[0, 2]])  # the white formula is low for R, B
    np.testing.assert_allclose(naive[1, 1], truth[1, 1], rtol=0.05)  # green is not resampled
    with pytest.raises(InputError, match="filters"):
        sep.density_noise(d, filters=filters[:2])


def test_separation_with_centred_noise_needs_the_filters():
    """Sensor noise centred with R and B (as :func:`labrig.pipeline.pair_images` gives it): told the
    centring filters, the separation stays within a degree; taken for white noise, it turns by about 7."""
    from labrig.analysis import bayer

    filters = bayer.centring_filters("RGGB")
    for seed in range(3):
        d, _cm, _ch, _ = skin(seed, ("blobs", "blobs"), noise=0.0)
        white = np.random.default_rng(200 + seed).normal(size=d.shape) * np.array([0.02, 0.014, 0.03])
        noise, _ = bayer.centre_binned(white, "RGGB")
        told = sep.separate(d + noise, noise_filters=filters)
        assert told.diagnostics["noise_corrected"]
        assert basis_error_deg(told.B) < 1.0, seed
        assert basis_error_deg(sep.separate(d + noise).B) > 3.0, seed


def test_physical_flag_for_negative_pigment_vectors():
    assert sep.is_physical(sep.DEFAULT_MELANIN, sep.DEFAULT_HEMOGLOBIN)
    assert sep.is_physical(np.array([0.0, 0.7, 0.7]))
    assert sep.is_physical(np.array([-0.01, 0.7, 0.7]))  # within a degree of non-negative
    assert not sep.is_physical(sep.DEFAULT_MELANIN, np.array([-0.49, 0.46, 0.74]))  # the old demo's failure
    d, *_ = skin(0)
    assert sep.separate(d).diagnostics["physical"]


def test_a_painted_region_takes_its_pixels_not_its_box():
    # A painted mask over the left two thirds and a 4-row stroke across the top has the whole image as its box:
    # ICA on the box takes the lesion in and is biased, ICA on the painted pixels is not.
    d = lesion_skin()
    painted = np.zeros((240, 480), dtype=bool)
    painted[:, :320] = True
    painted[:4, :] = True
    region = MaskRegion.of(painted, "test")
    box = sep.separate(d, region=(slice(region.r0, region.r1), slice(region.c0, region.c1)))
    res = sep.separate(d, region=region)
    assert basis_error_deg(res.B) < 1.0 < basis_error_deg(box.B)
    assert not res.valid[100, 400] and res.valid[100, 100]
    with pytest.raises(InputError, match="region's mask has shape"):
        sep.separate(d, region=MaskRegion(0, 10, 0, 10, np.ones((10, 10), dtype=bool)))
