"""How close can pigment separation come to the true hemoglobin vector of the simulated face, and why not closer?

Run: ``python bench/separation_blur.py`` (``--seeds 20261213 1 2``: world seeds, the first is the demo's;
``--lag L``: the separation's lag, default 2).

The simulated skin (:mod:`labrig.sim.render`) puts hemoglobin in the dermis, before the subsurface blur,
and melanin in the epidermis, after it:

    d_c = beta_c + b_M,c c_M - ln( h_c ** exp(-b_H,c c_H + ln s) )                                 (1)

with h_c the dermis PSF of channel c and s the shading. The density model of the separation
(:mod:`labrig.analysis.separation`, d = b_M c_M + b_H c_H + c_S 1) is (1) without the blur. For every seed
the bench takes the face's own true maps (c_M, c_H, s, on the 2 x 2 superpixel grid of the demo) and feeds
the same separation, ``separate(d)``, three images that differ in one step at a time:

* ``density model``: d = b_M c_M + b_H c_H - ln s, exact (1) without the blur;
* ``blurred, linear``: d = b_M c_M + h_c ** (b_H,c c_H - ln s), the blur of (1) without its logarithm
  (the DCT convolution of the renderer, with the true transfers);
* ``rendered``: the renderer's noise-free diffuse exitance, binned to superpixels (all of (1));
* each with white noise of the demo's level (the std of noisy minus noise-free density of the demo's
  centred superpixels: 0.011, 0.010, 0.020 in R, G, B), marked ``+ noise``.

Rows give the angle of the separated melanin and hemoglobin vectors to the true ones, the separation's
score (its own estimate of its imprecision, degrees) and its run time. What they show (3 seeds, see the
closing note of issue 5 for the figures):

* the blur turns the hemoglobin vector by 9-12 degrees, with or without noise: the density model does not
  hold for light that crossed the dermis (its direction at spatial frequency f is H_c(f) b_H,c, not b_H);
* even where the density model holds exactly, the face's own maps give errors of up to about 2 degrees
  noise-free and 4 with the demo's noise: the frame (32 x 24 mm; hemoglobin varies on 1.2 mm) holds few
  independent samples, and two independent smooth textures are correlated in one frame (``corr(c_M, c_H)``
  of the truth, printed per seed). ICA can only make the maps independent *in the frame*.

The last rows of each seed show what a separation that models the blur would face. At every DCT frequency
the linear model ``blurred, linear`` has three unknowns (C_M, C_H, C_S) for three channels, so a hemoglobin
vector 5 degrees off explains the image as exactly as the true one (residual at rounding level): the image
alone does not pick the basis, only the look of the maps does (their independence, here the melanin map's
correlation with the truth), and that is limited by the frame as above.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import scipy.fft

from labrig.analysis.separation import separate
from labrig.sim import render
from labrig.sim.config import WorldConfig
from labrig.sim.world import World

#: Density noise std per channel (R, G, B) of the demo's centred superpixels (noisy minus noise-free).
DEMO_NOISE = np.array([0.0114, 0.0101, 0.0197])


def _bin2(a: np.ndarray) -> np.ndarray:
    """Mean over 2 x 2 tiles (the superpixel grid), float64."""
    h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    return a[:h, :w].astype(np.float64).reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))


def _dct(a: np.ndarray) -> np.ndarray:
    return scipy.fft.dctn(a, type=2, norm="ortho", axes=(0, 1))


def _idct(a: np.ndarray) -> np.ndarray:
    return scipy.fft.idctn(a, type=2, norm="ortho", axes=(0, 1))


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, c)))


def _turn(v: np.ndarray, toward: np.ndarray, deg: float) -> np.ndarray:
    """``v`` turned by ``deg`` in the plane of ``v`` and ``toward``."""
    u = toward - (toward @ v) * v
    u /= np.linalg.norm(u)
    out = math.cos(math.radians(deg)) * v + math.sin(math.radians(deg)) * u
    return out / np.linalg.norm(out)


def _unmix(d: np.ndarray, transfer: np.ndarray, b_m: np.ndarray, b_h: np.ndarray) -> np.ndarray:
    """Per-frequency least squares of D = b_M C_M + H o (b_H C_H + C_S), a 3 x 3 solve per DCT coefficient
    (a 1e-12 ridge on C_H, C_S where the blur leaves nothing); returns the maps (h, w, 3)."""
    big_d = _dct(d - d.mean(axis=(0, 1)))
    h = np.moveaxis(transfer, 0, -1)
    a = np.empty(h.shape[:2] + (3, 3))
    a[..., :, 0] = b_m
    a[..., :, 1] = h * b_h
    a[..., :, 2] = h
    ata = np.einsum("...ci,...cj->...ij", a, a)
    ata[..., 1, 1] += 1e-12
    ata[..., 2, 2] += 1e-12
    rhs = np.einsum("...ci,...c->...i", a, big_d)
    return _idct(np.linalg.solve(ata, rhs[..., None])[..., 0])


def _blurred_linear(c_m: np.ndarray, c_h: np.ndarray, c_s: np.ndarray, transfer: np.ndarray, b_m: np.ndarray,
                    b_h: np.ndarray) -> np.ndarray:
    dermis = c_h[..., None] * b_h + c_s[..., None]
    return c_m[..., None] * b_m + _idct(_dct(dermis) * np.moveaxis(transfer, 0, -1))


def face(seed: int) -> dict:
    """The face's true maps, transfers and noise-free rendered density on the superpixel grid."""
    cfg = WorldConfig(seed=seed)
    gt = render.ground_truth(World(cfg), "skin")
    assert gt.melanin is not None and gt.hemoglobin is not None and gt.psf_model is not None
    px = 2 * cfg.optics.pixel_mm
    c_m, c_h, shading = _bin2(gt.melanin), _bin2(gt.hemoglobin), _bin2(gt.shading)
    exitance = np.stack([_bin2(gt.diffuse_exitance[c]) for c in range(3)], axis=-1)
    h, w = c_m.shape
    f = np.hypot((np.arange(h) / (2 * h * px))[:, None], (np.arange(w) / (2 * w * px))[None, :])
    transfer = np.stack([gt.psf_model.transfer(f, gt.theta[c]) for c in range(3)])
    skin = gt.sample.skin
    assert skin is not None
    return dict(c_m=c_m, c_h=c_h, c_s=-np.log(shading), transfer=transfer,
                rendered=-np.log(exitance / exitance.mean(axis=(0, 1))),
                b_m=np.asarray(skin.b_melanin), b_h=np.asarray(skin.b_hemoglobin))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[20261213, 1, 2])
    ap.add_argument("--lag", type=int, default=2, help="lag of the separation's gradient plane (default 2)")
    args = ap.parse_args()
    print(f"{'seed':>9}  {'image':28s} {'melanin deg':>11} {'hemoglobin deg':>14} {'score':>6} {'s':>5}")
    for seed in args.seeds:
        fc = face(seed)
        b_m, b_h = fc["b_m"], fc["b_h"]
        rng = np.random.default_rng(seed)
        noise = rng.standard_normal(fc["c_m"].shape + (3,)) * DEMO_NOISE
        model = fc["c_m"][..., None] * b_m + fc["c_h"][..., None] * b_h + fc["c_s"][..., None]
        blurred = _blurred_linear(fc["c_m"], fc["c_h"], fc["c_s"], fc["transfer"], b_m, b_h)
        for name, d in (("density model", model), ("density model + noise", model + noise),
                        ("blurred, linear", blurred), ("blurred, linear + noise", blurred + noise),
                        ("rendered", fc["rendered"]), ("rendered + noise", fc["rendered"] + noise)):
            t0 = time.perf_counter()
            r = separate(d, mask=np.isfinite(d).all(axis=-1), rng=0, lag=args.lag)  # shadowed: -ln 0
            dt = time.perf_counter() - t0
            print(f"{seed:>9}  {name:28s} {_angle(r.B[:, 0], b_m):11.2f} {_angle(r.B[:, 1], b_h):14.2f} "
                  f"{float(r.score):6.2f} {dt:5.2f}")
        corr = np.corrcoef(fc["c_m"].ravel(), fc["c_h"].ravel())[0, 1]
        print(f"{seed:>9}  true maps: corr(c_M, c_H) = {corr:+.3f}")
        for label, bh in (("the true basis", b_h), ("b_H turned 5 deg to b_M", _turn(b_h, b_m, 5.0)),
                          ("b_H turned 5 deg off the plane", _turn(b_h, np.cross(b_h, b_m), 5.0))):
            maps = _unmix(blurred, fc["transfer"], b_m, bh)
            again = _blurred_linear(maps[..., 0], maps[..., 1], maps[..., 2], fc["transfer"], b_m, bh)
            resid = float(np.sqrt(np.mean((again - (blurred - blurred.mean(axis=(0, 1)))) ** 2)))
            cm_corr = np.corrcoef(maps[..., 0].ravel(), fc["c_m"].ravel())[0, 1]
            print(f"{seed:>9}  {label:30s} explains the image to {resid:.1e} rms (image rms "
                  f"{float(blurred.std()):.2f}); melanin map vs truth: corr {cm_corr:.5f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
