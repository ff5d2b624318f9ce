"""Benchmark: what the skin-only edit costs on top of the translucency change it wraps.

Question: when the skin fills the frame, how much slower is ``edit_skin`` (the CLI's default path: fill,
change on the box, mean restore, blend) than ``change_translucency`` on the same image; and when the skin
covers a face-sized part, how much does editing only its box save? Also the fill alone, and the peak resident
memory (RSS, pocketfft's scratch included) of each, beside the image's own size.

Scene: skin from the density model (default basis, textured maps, Skin1 dipole blur) at 0.1 mm/px, x2 change,
the component method, float64. The masked scene is the same frame with the skin in a centred ellipse holding
about 30 % of the pixels (a portrait). Times are the best of ``--reps`` alternated runs, ratios against the
plain ``change_translucency`` row of the same run. Targets (docs/real_images.md): the full-frame skin edit at
most 1.25x the change (the fill and blend are a few passes over the box), the face-sized one faster than the
whole-frame change, the edit with its uncertainty (issue 15, item 7) at most 3x the face-sized edit, and peak
RSS above the imports at most 20x the image (float64 RGB: the three component maps, the filled image, the
edit and the padded FFT frames of the change; measured 16x at 1024x768).

Run: ``python bench/skin_edit.py`` (``--size 1024x768`` for a quick run).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from scipy import ndimage

from labrig.analysis.edit_uncertainty import result_sd
from labrig.analysis.fill import push_pull_fill
from labrig.analysis.skin_edit import edit_skin
from labrig.analysis.translucency import B_DEFAULT, change_translucency, parse_psf_spec, separate_with_basis

SKIN1 = parse_psf_spec("dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")
PIXEL_MM = 0.1


def scene(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    c = np.stack([0.6 + 0.2 * ndimage.gaussian_filter(rng.standard_normal((h, w)), s) for s in (1.5, 4.0, 8.0)],
                 axis=-1)
    img = np.exp(-c @ B_DEFAULT.T)
    yy, xx = np.mgrid[0:h, 0:w]
    face = ((yy - h / 2) / (0.42 * h)) ** 2 + ((xx - w / 2) / (0.23 * w)) ** 2 <= 1.0
    return img, face.astype(np.float64)


def best(fn, reps: int) -> float:
    t = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return min(t)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="2048x1536")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # imports and the scene
    img, face = scene(h, w)
    full = np.ones((h, w))
    tgt = SKIN1.scaled(2.0)

    def plain_change():
        change_translucency(img, None, separate_with_basis(img), SKIN1, tgt, PIXEL_MM, noise=0.005)

    runs = {
        "change_translucency (whole frame)": plain_change,
        "edit_skin, skin fills the frame": lambda: edit_skin(img, full, SKIN1, tgt, PIXEL_MM, basis=B_DEFAULT,
                                                              density_noise=0.005),
        "edit_skin, face-sized skin (30 %)": lambda: edit_skin(img, face, SKIN1, tgt, PIXEL_MM, basis=B_DEFAULT,
                                                                density_noise=0.005),
        "push_pull_fill alone (3 maps)": lambda: push_pull_fill(np.moveaxis(img, -1, 0), face),
        # --uncertainty: the edit and its per-pixel sd from the PSF posterior (one extra edit per parameter)
        "edit + uncertainty, face-sized skin": lambda: result_sd(
            lambda s, t: edit_skin(img, face, s, t, PIXEL_MM, basis=B_DEFAULT, density_noise=0.005).image, SKIN1,
            [np.diag([0.05**2, 0.03**2])] * 3, lambda s: s.scaled(2.0)),
    }
    plain_change()  # warm the kernel cache and the FFT plans: every row is warm
    times = {k: [] for k in runs}
    for _ in range(a.reps):
        for k, fn in runs.items():
            times[k].append(best(fn, 1))
    base = min(times["change_translucency (whole frame)"])
    print(f"{w}x{h} px, x2 change, component method, float64, best of {a.reps}\n")
    print(f"{'what':<36} {'time':>8} {'ratio':>7}")
    for k, v in times.items():
        print(f"{k:<36} {min(v):7.2f}s {min(v) / base:6.2f}x")
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    mb = img.nbytes / 2**20
    print(f"\npeak RSS of the process {rss_mb:.0f} MB, {rss0:.0f} MB of it before the scene (imports); above that "
          f"{rss_mb - rss0:.0f} MB = {(rss_mb - rss0) / mb:.1f}x the image ({mb:.0f} MB, float64 RGB)")


if __name__ == "__main__":
    main()
