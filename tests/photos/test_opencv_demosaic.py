"""Issue 16, item 4 ("never wilder on the skin than the plain method"), on demosaics labrig did not write: OpenCV's
bilinear, edge-aware (EA) and VNG demosaics (cv2.cvtColor's Bayer conversions) of the 8-bit sRGB mosaic of
bench/real_images.py's density-model face, with ISO-1600-like noise of 6 codes on every photosite, x0.5
through labrig's path (``prepare`` with no face detector, ``retouch``), the component against the plain method.

Only the bilinear one is what eq. (2) models; OpenCV's bilinear and EA demosaics keep its signature (found; the
noise taken 0.65-0.88 of the truth), VNG does not (the white estimate, 0.59-0.69 of it). Measured at 240 x 300 px
(2026-12-25), fine-detail gain and PSNR to the input, components against plain:

    light skin: bilinear x1.015 / 44.2 dB against x1.078 / 35.3; EA x1.013 / 42.6 against x1.088 / 35.0;
                VNG x1.018 / 39.1 against x1.053 / 33.3
    dark skin:  bilinear x1.077 / 37.0 against x1.446 / 28.2; EA x1.142 / 37.4 against x1.358 / 28.8;
                VNG x1.009 / 40.6 against x1.258 / 26.0
"""

from __future__ import annotations

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

NOISE_CODES = 6.0


def _opencv_camera(code: int):
    """degraded_input for the bench: the face's sRGB codes plus NOISE_CODES of white noise per photosite, sampled
    on an RGGB mosaic, rounded to 8 bits, demosaiced by OpenCV with ``code``, read back as linear light."""
    from labrig.imageio import linear_to_srgb, srgb_to_linear

    def degraded(clean: np.ndarray, how: str, rng: np.random.Generator):
        import cv2

        codes = np.clip(linear_to_srgb(np.clip(clean, 0.0, 1.0)), 0.0, 1.0) * 255.0
        noisy = codes + NOISE_CODES * rng.standard_normal(codes.shape)
        mosaic = np.empty(codes.shape[:2])
        mosaic[0::2, 0::2] = noisy[0::2, 0::2, 0]  # R
        mosaic[0::2, 1::2] = noisy[0::2, 1::2, 1]  # G
        mosaic[1::2, 0::2] = noisy[1::2, 0::2, 1]  # G
        mosaic[1::2, 1::2] = noisy[1::2, 1::2, 2]  # B
        raw = np.clip(np.round(mosaic), 0, 255).astype(np.uint8)
        # OpenCV names Bayer patterns by the second row's first two sites: an RGGB tile is its "BG"
        rgb = cv2.cvtColor(raw, code).astype(np.float64)
        return srgb_to_linear(rgb / 255.0), None

    return degraded


@pytest.mark.parametrize("name", ["bilinear", "EA", "VNG"])
def test_the_component_method_is_no_wilder_than_plain_on_opencvs_demosaics(name):
    import cv2

    code = {"bilinear": cv2.COLOR_BayerBG2RGB, "EA": cv2.COLOR_BayerBG2RGB_EA,
            "VNG": cv2.COLOR_BayerBG2RGB_VNG}[name]
    bench = load_bench("real_images")
    bench.degraded_input = _opencv_camera(code)
    rows = bench.degraded_sharpening(melanins=(0.6, 1.8), shape=(240, 300), inputs=("+ ISO 1600 noise",))
    assert len(rows) == 4
    for comp, plain in zip(rows[0::2], rows[1::2], strict=True):
        assert (comp["method"], plain["method"]) == ("components", "plain")
        assert comp["hf"] <= plain["hf"] and comp["psnr"] >= plain["psnr"], (name, comp["hf"], plain["hf"],
                                                                              comp["psnr"], plain["psnr"])
        # the noise it took: not above the truth (so the sharpening is not cut for nothing), and not far below
        est, true = np.mean(comp["sigma_est"]), np.mean(comp["sigma_true"])
        assert 0.5 * true <= est <= 1.05 * true, (name, est, true)
        found = any("demosaiced bilinearly" in n for n in comp["notes"])
        assert found == (name != "VNG"), (name, comp["notes"])
