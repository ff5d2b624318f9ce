"""Issue 16, item 4: the bilinear demosaic's noise model (analysis/photo_noise.py eq. 2, ``bayer_raw_sigma``) on a
camera closer to a real one than bench/real_images.py's ``camera`` (which demosaics the 8-bit sRGB codes): the
photosites' noise in linear light, the bilinear demosaic on the linear raw, then the camera's colour matrix
(camera RGB -> sRGB primaries, rows summing to 1), then the sRGB curve and 8 bits.

Without a colour matrix the signature survives the tone curve (locally affine) and the model holds. A colour matrix
mixes the other channels' demosaiced noise into each channel, so R's and B's operator no longer reads only the
rounding off their sampling lattice (R's phases 3.5, 1.7, 1.7, 1.0 codes against 2.0, 0.25, 0.25, 0.25 without
it, on this face): the mosaic is not found, the white estimate reads 2.3 codes against 11 true, and x0.5 with the
component method sharpens that noise more than plain (fine detail x1.50 against x1.02; PSNR 32.7 against
37.3 dB; on dark skin, melanin 1.8: x2.03 against x1.13). The strict xfail records that."""

from __future__ import annotations

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

#: a camera colour matrix of the usual size (diagonal 1.6-1.8; rows sum to 1, so white stays white)
CCM = np.array([[1.8, -0.6, -0.2], [-0.25, 1.6, -0.35], [0.0, -0.6, 1.6]])


def _camera(bench, clean: np.ndarray, ccm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Linear RGB as read from the 8-bit sRGB file of ``clean`` (linear sRGB) taken at ISO 1600 (the bench's
    Poisson-Gaussian photosite noise, RGGB) through a bilinear demosaic on the linear raw and ``ccm``."""
    from scipy import ndimage

    from labrig.imageio import linear_to_srgb, srgb_to_linear

    raw = np.clip(clean @ np.linalg.inv(ccm).T, 0.0, None)  # what the sensor saw, so that ccm gives clean back
    full = bench.PHONE_FULL_WELL_E / bench.HIGH_ISO_GAIN
    e = raw * full
    raw = (e + np.sqrt(e) * rng.standard_normal(e.shape) + bench.PHONE_READ_NOISE_E * rng.standard_normal(e.shape)) / full
    mosaic = np.zeros_like(raw)
    mosaic[0::2, 0::2, 0] = raw[0::2, 0::2, 0]
    mosaic[0::2, 1::2, 1] = raw[0::2, 1::2, 1]
    mosaic[1::2, 0::2, 1] = raw[1::2, 0::2, 1]
    mosaic[1::2, 1::2, 2] = raw[1::2, 1::2, 2]
    # bilinear demosaic (Gunturk et al. 2005): R and B by (1/2, 1, 1/2)^T (1/2, 1, 1/2), G by the cross
    h_rb = np.outer([0.5, 1.0, 0.5], [0.5, 1.0, 0.5])
    h_g = np.array([[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]])
    dem = np.stack([ndimage.convolve(mosaic[..., k], h_g if k == 1 else h_rb, mode="mirror") for k in range(3)], -1)
    codes = np.round(np.clip(linear_to_srgb(np.clip(dem @ ccm.T, 0.0, 1.0)), 0.0, 1.0) * 255.0)
    return srgb_to_linear(codes / 255.0)


def _rows(ccm: np.ndarray) -> tuple[dict, dict]:
    bench = load_bench("real_images")
    bench.degraded_input = lambda clean, how, rng: (_camera(bench, clean, ccm, rng), None)
    comp, plain = bench.degraded_sharpening(melanins=(0.6,), shape=(240, 300), inputs=("+ ISO 1600 noise",))
    assert (comp["method"], plain["method"]) == ("components", "plain")
    return comp, plain


def test_the_model_holds_for_a_demosaic_on_linear_raw_before_the_tone_curve():
    comp, plain = _rows(np.eye(3))
    assert any("Bayer mosaic" in n for n in comp["notes"])
    assert comp["sigma_est"] == pytest.approx(comp["sigma_true"], rel=0.2)  # measured 6.04 against 6.56
    assert comp["hf"] <= plain["hf"] and comp["psnr"] >= plain["psnr"]  # measured x1.012 / 43.5 dB, x1.045 / 35.6


@pytest.mark.xfail(strict=True, reason="a colour matrix after the demosaic hides the bilinear signature: the white "
                   "estimate reads 2.3 codes against 11 and the component method sharpens that noise more than plain")
def test_a_colour_matrix_after_the_demosaic():
    comp, plain = _rows(CCM)
    assert comp["hf"] <= plain["hf"] and comp["psnr"] >= plain["psnr"]
