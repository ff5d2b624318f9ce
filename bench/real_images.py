"""Benchmark: the translucency tools on real photographs and on ground truth degraded as photographs are.

Question 1: on ordinary colour portraits that ship in public packages (labrig/ui/photos.py: scikit-image's
astronaut, Matplotlib's Grace Hopper; public domain), with the README's command (Skin1 dipole, 0.25 mm per
pixel), does the edit keep the face's colour, leave what is not skin alone, and degrade gracefully when asked
to sharpen? Each photograph runs labrig's path (``labrig.retouch``: skin map, ICA on the skin or the default
basis, the change on the filled skin, blend), with the component and the plain per-channel method, next to
the whole-frame change labrig made before the skin map ("frame"). Scores are taken on hand-drawn regions:

- ``recall``: share of the drawn face skin inside the skin map; ``not skin``: share of the drawn non-skin
  regions inside it;
- ``x2 shift``: largest per-channel change of the face's mean linear colour at x2 (target <= 3 %);
- ``x2 HF``: the face's fine detail (mean squared Laplacian of luminance) after / before, at x2;
- ``x2 other``: largest change of a non-skin pixel, in 8-bit levels (target <= 3);
- ``x2 clip``: share of pixels newly clipped at x2 (target <= 1 %);
- ``x0.5 PSNR`` / ``x0.5 HF``: the face after sharpening against the original (not wilder than plain);
- ``round trip``: x2, written as 8 bits, then x0.5 from the x2 PSF with the same basis, PSNR of the face
  (target: at least the plain method's);
- ``face mm/px`` / ``x2 @face``: the pixel scale the photograph's face suggests (``labrig.faces.scale_from_faces``,
  the estimate ``labrig translucency`` prints) and the x2 shift there: the 3 % target is judged at that scale.

Question 2: does the skin map hold across skin tones and the defects of real images? Synthetic skin (the
density model, default basis, textured melanin and hemoglobin, smooth shading) of five melanin levels in an
elliptical face on blue, grey, green and white backgrounds, then degraded: 8-bit sRGB, JPEG quality 75 with
4:2:0 chroma, and a Bayer RGGB mosaic demosaiced bilinearly (OpenCV), all without a face detector (the
generic chroma model). Recall and precision against the known skin, per tone and degradation.

Question 3 (issue 16, item 4): sharpening a JPEG (a shipped portrait saved here at quality 75, 4:2:0) regularized by
the JPEG's own noise model (quantization tables, chroma subsampling, per frequency and component) against the white
noise level and the plain method: PSNR to the input, high-frequency gain, clipping, and the delivered against the
nominal transfer up to the frequency where the signal is above the noise; and what the model costs (reading the
coding, the edit), as ratios in one run.

Question 4 (issue 16, item 8): what moves the face's mean colour at x2 (``shift_decomposition``): labrig's path, the
change without its mean gain, shading or hemoglobin changed alone, no fill, and the change with a reflecting skin edge
(light exchanged only between skin pixels: the image's light conserved exactly), per photograph and pixel scale.

Question 5 (issue 16, item 4): sharpening (x0.5) on ground truth degraded as photographs are (``degraded_sharpening``):
the density-model face through 8-bit, JPEG 75 4:2:0, a bilinear demosaic, phone sensor noise at base ISO before the
mosaic, an unsharp mask after it, ISO 1600-class noise with and without a phone's noise reduction; is the component
method ever wilder than plain, and does it deliver the change where the signal is above the true noise? And what the
white noise estimate reads there (``noise_estimates``).

Run: ``python bench/real_images.py``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN_RGB, DEFAULT_MELANIN_RGB
from labrig.analysis.translucency import change_translucency, parse_psf_spec
from labrig.imageio import read_image, srgb_to_linear
from labrig.ui import photos


def frame_scores(name: str) -> dict:
    """The whole-frame change (``--mask all``), the behaviour before the skin map, on the same regions."""
    photo = photos.PHOTOS[name]
    path = photos.photo_path(name)
    assert path is not None
    x = read_image(path).rgb
    hw = x.shape[:2]
    face = photos.region_mask(hw, photo.face, cut=photo.face_cut)
    other = photos.region_mask(hw, boxes=photo.not_skin)
    src = parse_psf_spec(photos.SOURCE_PSF)
    p = photos.PIXEL_MM
    up = change_translucency(x, None, None, src, src.scaled(2.0), p).image
    down = change_translucency(x, None, None, src, src.scaled(0.5), p).image
    upq = srgb_to_linear(photos.codes8(up) / 255.0)
    back = change_translucency(upq, None, None, src.scaled(2.0), src, p).image
    c0 = photos.codes8(x)
    cu, cd, cb = photos.codes8(up), photos.codes8(down), photos.codes8(back)
    return {"x2_mean_shift": float(np.max(np.abs(up[face].mean(0) / x[face].mean(0) - 1))),
            "x2_smoothing": photos.fine_detail(cu, face) / photos.fine_detail(c0, face),
            "x2_not_skin_levels": float(np.max(np.abs(cu[other] - c0[other]))),
            "x2_new_clipped": float(np.mean(np.any(up > 1, 2) & ~np.any(x >= 1, 2) | np.any(up < 0, 2))),
            "x05_psnr": photos.psnr(cd[face], c0[face]), "x05_sharpening": photos.fine_detail(cd, face) / photos.fine_detail(c0, face),
            "roundtrip_psnr": photos.psnr(cb[face], c0[face]), "face_recall": 1.0, "not_skin_in_map": 1.0}


def face_scale_shift(name: str, method: str) -> tuple[float, float]:
    """(the pixel scale the photograph's own face suggests, mm/px; the face's largest per-channel mean shift at x2 at
    that scale) for ``method`` ("components", "plain", or "frame plain": the whole frame per channel). The scale is
    ``labrig.faces.scale_from_faces`` of the faces found, the estimate ``labrig translucency`` prints."""
    from labrig.faces import detect_faces, scale_from_faces
    from labrig.retouch import prepare, retouch

    img = read_image(photos.photo_path(name))  # type: ignore[arg-type]
    x = img.rgb
    photo = photos.PHOTOS[name]
    face = photos.region_mask(x.shape[:2], photo.face, cut=photo.face_cut)
    found = detect_faces(x)
    p = scale_from_faces(found)
    if p is None:
        return float("nan"), float("nan")
    src = parse_psf_spec(photos.SOURCE_PSF)
    if method == "frame plain":
        up = change_translucency(x, None, None, src, src.scaled(2.0), p).image
    else:
        prep = prepare(x, img.encoding, method=method, pixel_mm=p, faces=found,
                       chroma_subsampling=getattr(img, "chroma_subsampling", None), jpeg=getattr(img, "jpeg", None))
        up = retouch(prep, src, src.scaled(2.0), p).image
    return p, float(np.max(np.abs(up[face].mean(axis=0) / x[face].mean(axis=0) - 1.0)))


def real_photographs() -> None:
    print("Real photographs (README command: Skin1 dipole, 0.25 mm/px; regions drawn by hand)\n")
    head = (f"{'photo':<13} {'method':<11} {'recall':>6} {'not skin':>8} {'x2 shift':>8} {'x2 HF':>6} "
            f"{'x2 other':>8} {'x2 clip':>7} {'x0.5 PSNR':>9} {'x0.5 HF':>7} {'round trip':>10} {'face mm/px':>10} "
            f"{'x2 @face':>8} {'time':>6}")
    print(head)
    print("-" * len(head))
    for name in photos.available():
        rows = []
        for method in ("components", "plain"):
            t = time.perf_counter()
            s = photos.score_photo(name, method=method)
            rows.append((method, s, time.perf_counter() - t))
        t = time.perf_counter()
        rows.append(("frame plain", frame_scores(name), time.perf_counter() - t))
        for method, s, dt in rows:
            p_face, at_face = face_scale_shift(name, method)
            print(f"{name:<13} {method:<11} {s['face_recall']:6.3f} {s['not_skin_in_map']:8.3f} "
                  f"{100 * s['x2_mean_shift']:7.2f}% {s['x2_smoothing']:6.3f} {s['x2_not_skin_levels']:8.0f} "
                  f"{100 * s['x2_new_clipped']:6.2f}% {s['x05_psnr']:7.1f}dB {s['x05_sharpening']:7.3f} "
                  f"{s['roundtrip_psnr']:8.1f}dB {p_face:10.3f} {100 * at_face:7.2f}% {dt:5.1f}s")
    print("\n'frame plain' is the whole frame changed per channel (labrig translucency --mask all --method plain);"
          "\nits recall/not-skin columns are 1 by construction. Time: the three edits and their preparation."
          "\nface mm/px: the scale the photograph's largest face suggests (labrig.faces.scale_from_faces, the estimate "
          "labrig translucency prints: a face box ~140 mm wide); x2 @face: the x2 shift at that scale. The 3 % target "
          "is judged there; the other columns are at the README's 0.25 mm/px.")


def tone_scene(melanin: float, rng: np.random.Generator, shape=(240, 300)):
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    skin = ((yy - h / 2) / (0.38 * h)) ** 2 + ((xx - w / 2) / (0.22 * w)) ** 2 <= 1.0
    bm, bh = np.asarray(DEFAULT_MELANIN_RGB), np.asarray(DEFAULT_HEMOGLOBIN_RGB)
    from scipy import ndimage

    tex = lambda s: ndimage.gaussian_filter(rng.standard_normal((h, w)), s)  # noqa: E731
    c_m = melanin * (1 + 2.0 * tex(2.0))
    c_h = 0.5 * (1 + 2.0 * tex(4.0))
    c_s = 0.1 + 0.25 * (((xx - w / 2) / (0.22 * w)) ** 2)
    d = c_m[..., None] * bm + c_h[..., None] * bh + c_s[..., None]
    bg = np.zeros((h, w, 3))
    for k, colour in enumerate([(0.05, 0.1, 0.5), (0.3, 0.3, 0.3), (0.1, 0.4, 0.1), (0.85, 0.85, 0.85)]):
        bg[:, k * w // 4:(k + 1) * w // 4] = colour
    return np.where(skin[..., None], np.exp(-d), bg), skin


#: Melanin of the simulated rig's skin for the tone series (its ``skin.melanin_base``; the world's default is 0.25).
SIM_TONES = (0.25, 0.6, 1.2, 1.8, 2.4)


def sim_tone_session(folder: Path, tones=SIM_TONES, sensor=(640, 480)) -> Path:
    """The simulated rig's skin at each melanin level in ``tones``, captured as a real session is: the shipped
    sim rig pointed at a world that holds one skin sample per tone, a protocol of polarizer calibration, white
    and one PP/PS pair per tone (the camera's own Bayer sensor, noise and metering). Returns the session."""
    import dataclasses
    import json

    from labrig.sim.config import WorldConfig
    from labrig.sim.samples import skin_sample
    from labrig.ui.cli import main as labrig

    wc = WorldConfig()
    skins = tuple(dataclasses.replace(skin_sample(f"skin_{m:g}"), skin=dataclasses.replace(
        skin_sample().skin, melanin_base=float(m))) for m in tones)
    wc = wc.replace(sensor=dataclasses.replace(wc.sensor, width=sensor[0], height=sensor[1]),
                    samples=tuple(s for s in wc.samples if s.kind != "skin") + skins)
    world = folder / "tones-world.toml"
    world.write_text(wc.to_toml(), encoding="utf-8")
    rig_text = (Path(__file__).resolve().parents[1] / "labrig" / "rigs" / "sim.toml").read_text(encoding="utf-8")
    rig_text = rig_text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    rig_text = rig_text.replace("pixel_mm = 0.05", f"pixel_mm = {0.05 * 2048 / sensor[0]:g}")
    rig = folder / "tones-rig.toml"
    rig.write_text(rig_text, encoding="utf-8")
    series = ", ".join(json.dumps(s.id) for s in skins)
    proto = folder / "tones.toml"
    proto.write_text(f"""[protocol]
name = "skin-tones"
description = "The simulated skin at several melanin levels: one polarization pair each."

[[step]]
type = "polarizer_calibration"
sample = "phantom_0.5"
step_deg = 15

[[step]]
type = "white"

[[series]]
samples = [{series}]
steps = [{{ type = "change_sample" }}, {{ type = "pair" }}]
""", encoding="utf-8")
    out = folder / "tones.h5"
    rc = labrig(["run", str(proto), "--rig", str(rig), "-o", str(out), "--operator", "bench", "--no-progress"])
    if rc != 0:
        raise RuntimeError(f"labrig run of the tone series failed ({rc})")
    return out


def sim_tone_scenes(session_path: Path, tones=SIM_TONES):
    """(melanin, linear RGB scene, true skin mask) per tone: the captured diffuse skin (white-normalized,
    scaled so that the white standard reads 0.9) inside an ellipse, on the backgrounds of :func:`tone_scene`."""
    from labrig.pipeline import pair_images
    from labrig.session import open_session

    out = []
    with open_session(session_path) as s:
        for m in tones:
            cap = [c for c in s.captures() if c.kind == "pair" and c.sample == f"skin_{m:g}"][-1]
            diffuse = np.clip(np.nan_to_num(pair_images(s, cap).diffuse) * 0.9, 0, None)
            h, w = diffuse.shape[:2]
            yy, xx = np.mgrid[0:h, 0:w]
            skin = ((yy - h / 2) / (0.40 * h)) ** 2 + ((xx - w / 2) / (0.30 * w)) ** 2 <= 1.0
            bg = np.zeros((h, w, 3))
            for k, colour in enumerate([(0.05, 0.1, 0.5), (0.3, 0.3, 0.3), (0.1, 0.4, 0.1), (0.85, 0.85, 0.85)]):
                bg[:, k * w // 4:(k + 1) * w // 4] = colour
            out.append((m, np.where(skin[..., None], diffuse, bg), skin))
    return out


def degrade(rgb: np.ndarray, how: str) -> np.ndarray:
    import cv2

    from labrig.imageio import linear_to_srgb

    codes = np.round(np.clip(linear_to_srgb(np.clip(rgb, 0, 1)), 0, 1) * 255).astype(np.uint8)
    if how == "8-bit":
        out = codes
    elif how == "JPEG 75 4:2:0":
        ok, buf = cv2.imencode(".jpg", codes[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 75,
                                                          cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                                          cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420])
        dec = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        assert ok and dec is not None
        out = dec[..., ::-1]
    elif how == "demosaiced":
        mosaic = np.zeros(codes.shape[:2], np.uint8)
        mosaic[0::2, 0::2] = codes[0::2, 0::2, 0]
        mosaic[0::2, 1::2] = codes[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = codes[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = codes[1::2, 1::2, 2]
        # OpenCV names a Bayer pattern by the second row's second and third pixels: RGGB is its "BG"
        # (checked: a uniform colour comes back unchanged).
        out = cv2.cvtColor(mosaic, cv2.COLOR_BayerBG2RGB)
    else:
        raise ValueError(how)
    return srgb_to_linear(out.astype(np.float64) / 255.0)


def skin_map_scores(rgb: np.ndarray, truth: np.ndarray, how: str) -> tuple[float, float]:
    """(recall, precision) of labrig's skin map against ``truth`` on ``rgb`` degraded by ``how``."""
    from labrig.retouch import prepare

    img = rgb if how == "clean" else degrade(rgb, how)
    prep = prepare(img, "linear16" if how == "clean" else "srgb8", method="plain", faces=())
    on = prep.skin.weight > 0
    return float(np.mean(on[truth])), (float(np.mean(truth[on])) if on.any() else float("nan"))


def sim_tones() -> None:
    import tempfile

    print("\nSkin map on the simulated rig's skin at five melanin levels, captured through its camera (Bayer "
          "sensor, noise, metering), on the same backgrounds, then degraded (no face detector)\n")
    kinds = ("clean", "8-bit", "JPEG 75 4:2:0", "demosaiced")
    head = f"{'melanin':>7} " + " ".join(f"{k + ' rec/prec':>22}" for k in kinds)
    print(head)
    print("-" * len(head))
    with tempfile.TemporaryDirectory(prefix="labrig-bench-tones-") as tmp:
        t0 = time.perf_counter()
        scenes = sim_tone_scenes(sim_tone_session(Path(tmp)))
        for m, rgb, truth in scenes:
            cells = [f"{r:10.3f} /{p:6.3f}     " for r, p in (skin_map_scores(rgb, truth, how) for how in kinds)]
            print(f"{m:7.2f} " + " ".join(cells))
    print(f"\nMelanin: the simulated skin's base density (the world default 0.25); capture and scoring took "
          f"{time.perf_counter() - t0:.0f} s. The 'demosaiced' column demosaics a second time, after 8 bits.")


def tones() -> None:
    from labrig.retouch import prepare

    print("\nSkin map across skin tones and image defects (synthetic face, generic chroma model, no detector)\n")
    kinds = ("clean", "8-bit", "JPEG 75 4:2:0", "demosaiced")
    head = f"{'melanin':>7} " + " ".join(f"{k + ' rec/prec':>22}" for k in kinds)
    print(head)
    print("-" * len(head))
    for melanin in (0.2, 0.6, 1.2, 1.8, 2.4):
        rgb, truth = tone_scene(melanin, np.random.default_rng(int(10 * melanin)))
        cells = []
        for how in kinds:
            img = rgb if how == "clean" else degrade(rgb, how)
            prep = prepare(img, "linear16" if how == "clean" else "srgb8", method="plain", faces=())
            on = prep.skin.weight > 0
            rec = float(np.mean(on[truth]))
            prec = float(np.mean(truth[on])) if on.any() else float("nan")
            cells.append(f"{rec:10.3f} /{prec:6.3f}     ")
        print(f"{melanin:7.1f} " + " ".join(cells))
    print("\nMelanin in nepers of the default basis: 0.2 very light skin, 2.4 very dark skin.")


def _bands(a: np.ndarray, b: np.ndarray, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Hann-windowed radial bands (linear up to 0.5 cycle/px) of two maps: (centres, <|A|^2>, <|B|^2>, Re<A B*>)."""
    win = np.hanning(a.shape[0])[:, None] * np.hanning(a.shape[1])[None, :]
    fa = np.fft.fft2((a - a.mean()) * win)
    fb = np.fft.fft2((b - b.mean()) * win)
    fr = np.hypot(np.fft.fftfreq(a.shape[0])[:, None], np.fft.fftfreq(a.shape[1])[None, :])
    edges = np.linspace(0.0, 0.5, nb + 1)
    out = []
    for i in range(nb):
        s = (fr >= edges[i]) & (fr < edges[i + 1])
        n = a.size * float(np.mean(win**2))
        out.append((float(fr[s].mean()), float(np.mean(np.abs(fa[s]) ** 2)) / n, float(np.mean(np.abs(fb[s]) ** 2)) / n,
                    float(np.mean((fa[s] * fb[s].conj()).real)) / n))
    v = np.array(out)
    return v[:, 0], v[:, 1], v[:, 2], v[:, 3]


def _band_nominal(a: np.ndarray, nominal, nb: int) -> np.ndarray:
    """Per band of :func:`_bands`, the nominal transfer ``nominal(f)`` (f in cycles/px) weighted by the power of the
    Hann-windowed map ``a``: what ``cross / power`` of :func:`_bands` reads when the output is exactly the nominal
    transfer of ``a`` (the band centre's value misreads the lowest band, whose power sits near DC)."""
    win = np.hanning(a.shape[0])[:, None] * np.hanning(a.shape[1])[None, :]
    pw = np.abs(np.fft.fft2((a - a.mean()) * win)) ** 2
    fr = np.hypot(np.fft.fftfreq(a.shape[0])[:, None], np.fft.fftfreq(a.shape[1])[None, :])
    edges = np.linspace(0.0, 0.5, nb + 1)
    return np.array([float(np.sum(pw[s] * nominal(fr[s])) / np.sum(pw[s]))
                     for s in ((fr >= edges[i]) & (fr < edges[i + 1]) for i in range(nb))])


#: Per photograph, rows and columns of a box on the face's skin (the eyes and the mouth left out) whose transfer the
#: JPEG sharpening row measures: the edit changes the skin only, so a box holding eyes would read as undelivered.
CHEEKS = {"astronaut": (slice(110, 136), slice(192, 256))}


def jpeg_sharpening(quality: int = 75, subsampling: str = "4:2:0", scale: float = 0.5) -> None:
    """Issue 16, item 4: a shipped portrait (the astronaut, a lossless PNG) saved as a JPEG here, then sharpened
    (x0.5) through labrig's path with the JPEG's noise model (its quantization tables and chroma subsampling, per
    spatial frequency and component) against the white noise level and the plain per-channel method.

    Per row, on the hand-drawn face: PSNR to the JPEG as read, the high-frequency gain (fine detail after / before),
    newly clipped pixels; and per channel R, G, B the delivered transfer of the part of the density the edit
    changes (all of it for plain; hemoglobin and shading for the components: the density less b_M c_M), the
    cross-spectrum of output and input over the input's power per band, against the nominal ``min(H_t / H_s,
    max_gain)`` weighted by the input's power in the band (:func:`_band_nominal`); plain's on linear light, where it
    makes its change (the model's density noise times the box's mean x^2 there): ``f_sn`` the last band (cycles/mm) up to which the input's signal there stays above 4x the JPEG
    model's noise (the kernel, 1 + (r - 1) S/(S + N), then delivers at least 4/5 of the change r - 1), ``err`` the
    median |delivered / nominal - 1| over the bands up to it."""
    import dataclasses
    import os
    import tempfile

    from PIL import Image as PILImage

    from labrig.analysis.channel_psf import as_transfers
    from labrig.analysis.skin_edit import MAX_GAIN
    from labrig.retouch import basis_matrix, prepare, retouch

    if "astronaut" not in photos.available():
        print("\nJPEG sharpening: scikit-image is not installed (it ships the astronaut); skipped")
        return
    name = "astronaut"
    photo = photos.PHOTOS[name]
    src_path = photos.photo_path(name)
    assert src_path is not None
    codes = np.asarray(PILImage.open(src_path).convert("RGB"))
    with tempfile.TemporaryDirectory(prefix="labrig-bench-jpeg-") as tmp:
        path = os.path.join(tmp, "astronaut.jpg")
        PILImage.fromarray(codes).save(path, "JPEG", quality=quality, subsampling=subsampling)
        img = read_image(path)
    x = img.rgb
    hw = x.shape[:2]
    face = photos.region_mask(hw, photo.face, cut=photo.face_cut)
    box = CHEEKS[name]  # a box of the face between eyes and mouth where the skin map's weight is 1 (99 %)
    src = parse_psf_spec(photos.SOURCE_PSF)
    tgt = src.scaled(scale)
    p = photos.PIXEL_MM
    s_tr, t_tr = as_transfers(src), as_transfers(tgt)
    c0 = photos.codes8(x)
    print(f"\nJPEG quality {quality} {subsampling} of the {name} (0.25 mm/px, Skin1 dipole x{scale}): the JPEG noise "
          "model against one white level and the plain method")
    head = (f"{'method':<11} {'noise':<6} {'PSNR':>6} {'HF gain':>7} {'clip':>6}   "
            + "   ".join(f"{ch} f_sn/err" for ch in "RGB") + f" {'time':>6}")
    print(head)
    print("-" * len(head))
    for method in ("components", "plain"):
        prep = prepare(x, img.encoding, method=method, pixel_mm=p, chroma_subsampling=img.chroma_subsampling,
                       jpeg=img.jpeg)
        assert prep.jpeg_noise is not None
        b = None if prep.basis is None else basis_matrix(prep.basis)
        with np.errstate(divide="ignore", invalid="ignore"):
            d_in = -np.log(np.clip(x, 1e-6, None) / prep.skin.white)
        for noise in ("JPEG", "white"):
            pr = prep if noise == "JPEG" else dataclasses.replace(prep, jpeg_noise=None)
            t0 = time.perf_counter()
            res = retouch(pr, src, tgt, p)
            dt = time.perf_counter() - t0
            y = res.image
            cy = photos.codes8(y)
            clip = float(np.mean(np.any(y > 1, 2) & ~np.any(x >= 1, 2) | np.any(y < 0, 2)))
            with np.errstate(divide="ignore", invalid="ignore"):
                d_out = -np.log(np.clip(y, 1e-6, None) / prep.skin.white)
            cells = []
            for k in range(3):
                if b is None:  # plain changes linear light: its transfer is there, the noise x^2 times the density's
                    v_in, v_out = x[..., k], y[..., k]
                    noise_pw = prep.jpeg_noise.cov_array()[:, k, k] * float(np.mean(x[box][..., k] ** 2))
                else:
                    inv = np.linalg.inv(b)
                    cm_in = np.tensordot(d_in, inv[0], axes=([2], [0]))
                    v_in = d_in[..., k] - b[k, 0] * cm_in
                    v_out = d_out[..., k] - b[k, 0] * cm_in  # melanin is left as it was
                    vec = np.array([0.0, b[k, 1], 1.0])
                    noise_pw = np.einsum("a,nab,b->n", vec, prep.jpeg_noise.component_cov(b), vec)
                f, p_in, _, cross = _bands(v_in[box], v_out[box], 8)
                n_at = np.interp(f, prep.jpeg_noise.f_px, noise_pw)
                f_mm = f / p
                nominal = _band_nominal(v_in[box], lambda fp, k=k: np.minimum(  # type: ignore[misc]
                    t_tr[k](fp / p) / s_tr[k](fp / p), MAX_GAIN), 8)
                delivered = cross / p_in
                above = p_in > 5.0 * n_at  # signal power (less the noise) at least 4x the noise's
                last = int(np.argmin(above)) if not above.all() else len(f)
                err = float(np.median(np.abs(delivered[:last] / nominal[:last] - 1))) if last else float("nan")
                cells.append(f"{f_mm[last - 1] if last else 0:4.2f}/{err:5.3f}")
            print(f"{method:<11} {noise:<6} {photos.psnr(cy[face], c0[face]):5.1f}dB "
                  f"{photos.fine_detail(cy, face) / photos.fine_detail(c0, face):7.3f} {100 * clip:5.2f}%   "
                  + "   ".join(cells) + f" {dt:5.2f}s")
    print("\nf_sn: cycles/mm up to which the face's signal is above 4x the JPEG model's noise (per channel); err: the "
          "delivered transfer's median relative departure from the nominal there. 'plain white' is the plain method "
          "as it was.")


def jpeg_speed(size: tuple[int, int] = (2048, 1536), reps: int = 3) -> None:
    """What the JPEG noise model costs, in one run: reading a JPEG with its coding (the zero shares of its blocks)
    against the read alone, and the edit (x0.5, component method) regularized by the model against the white level.
    Ratios against the baseline of the same run (best of ``reps``, alternated)."""
    import dataclasses
    import os
    import tempfile

    from PIL import Image as PILImage

    import labrig.imageio as imageio
    from labrig.retouch import prepare, retouch

    rgb, _ = scene_for_speed(size)
    with tempfile.TemporaryDirectory(prefix="labrig-bench-jpeg-") as tmp:
        path = os.path.join(tmp, "scene.jpg")
        PILImage.fromarray(rgb).save(path, "JPEG", quality=75, subsampling="4:2:0")
        coding_fn = imageio._jpeg_coding
        times: dict[str, list[float]] = {"read": [], "read + coding": []}
        for _ in range(reps):
            for key in times:
                imageio._jpeg_coding = coding_fn if key == "read + coding" else (lambda a, side: None)
                t0 = time.perf_counter()
                img = read_image(path)
                times[key].append(time.perf_counter() - t0)
        imageio._jpeg_coding = coding_fn
        img = read_image(path)
    src = parse_psf_spec(photos.SOURCE_PSF)
    p = 0.1
    prep = prepare(img.rgb, img.encoding, basis="default", mask=np.ones(img.rgb.shape[:2]), pixel_mm=p,
                   faces=(), jpeg=img.jpeg)
    white = dataclasses.replace(prep, jpeg_noise=None)
    retouch(white, src, src.scaled(0.5), p)
    retouch(prep, src, src.scaled(0.5), p)  # warm: kernel tables and FFT plans of both
    ed: dict[str, list[float]] = {"edit, white level": [], "edit, JPEG model": []}
    for _ in range(reps):
        for key, pr in (("edit, white level", white), ("edit, JPEG model", prep)):
            t0 = time.perf_counter()
            retouch(pr, src, src.scaled(0.5), p)
            ed[key].append(time.perf_counter() - t0)
    print(f"\nJPEG noise model cost, {size[0]}x{size[1]} px JPEG q75 4:2:0, best of {reps} (ratios against the "
          "first row of each pair, same run)")
    for group in (times, ed):
        base = min(next(iter(group.values())))
        for key, v in group.items():
            print(f"  {key:<22} {min(v):6.3f}s {min(v) / base:5.2f}x")


def scene_for_speed(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """8-bit sRGB codes of the textured density-model skin (:func:`tone_scene`'s maps, no backdrop), (H, W, 3)."""
    from labrig.imageio import linear_to_srgb

    w, h = size
    rng = np.random.default_rng(3)
    from scipy import ndimage

    c = np.stack([0.5 + 0.3 * ndimage.gaussian_filter(rng.standard_normal((h, w)), s) for s in (1.5, 4.0, 12.0)], -1)
    lin = np.exp(-c @ np.column_stack([DEFAULT_MELANIN_RGB, DEFAULT_HEMOGLOBIN_RGB, np.ones(3)]).T)
    return np.round(linear_to_srgb(np.clip(lin, 0, 1)) * 255).astype(np.uint8), c


#: Sensor noise of a phone camera at base ISO for the degraded ground truth, in electrons: a full well of 4000 e-
#: (about 2000 e- per square micron of a 1.4 um pixel) and a read noise of 2.5 e- rms (R. N. Clark, "Digital camera
#: sensor performance summary", clarkvision.com: full wells scale with pixel area at roughly 1700-2000 e-/um^2 and
#: modern CMOS read noise is 1.5-3 e- at base ISO). Full scale (linear 1.0) is the full well.
PHONE_FULL_WELL_E = 4000.0
PHONE_READ_NOISE_E = 2.5
#: A camera's sharpening after demosaicing: unsharp mask of a Gaussian of 1 px, amount 0.8 (in the range of phone
#: and raw-converter defaults: radius 0.5-1.5 px, amount 50-100 %).
USM_SIGMA_PX, USM_AMOUNT = 1.0, 0.8
#: The high-ISO row's light, against base ISO: ISO 1600 on a base-ISO-100 phone collects 16x fewer electrons at the
#: same codes (the read noise in electrons kept), so the full well's codes hold 250 e-.
HIGH_ISO_GAIN = 16.0
#: A phone's noise reduction for the high-ISO row: in JFIF's YCbCr, luma smoothed by a Gaussian of 0.7 px and chroma by
#: one of 2 px (phones remove chroma noise far more strongly than luma noise, which holds the detail).
NR_LUMA_PX, NR_CHROMA_PX = 0.7, 2.0


def camera(rgb: np.ndarray, *, noise: bool, sharpen: bool, rng: np.random.Generator, iso_gain: float = 1.0,
           denoise: bool = False) -> np.ndarray:
    """8-bit sRGB codes (H, W, 3) of linear ``rgb`` through a phone-like camera: with ``noise`` shot and read noise
    (Poisson-Gaussian, :data:`PHONE_FULL_WELL_E` / ``iso_gain`` electrons at full scale, :data:`PHONE_READ_NOISE_E`)
    per photosite before the RGGB mosaic,
    8-bit sRGB, the mosaic demosaiced bilinearly (:func:`degrade`'s), with ``denoise`` a noise reduction
    (:data:`NR_LUMA_PX`, :data:`NR_CHROMA_PX`), then with ``sharpen`` an unsharp mask (:data:`USM_SIGMA_PX`,
    :data:`USM_AMOUNT`) on the codes."""
    from scipy import ndimage

    from labrig.analysis.photo_noise import JFIF_YCC
    from labrig.imageio import linear_to_srgb

    x = np.clip(rgb, 0, 1)
    if noise:
        full = PHONE_FULL_WELL_E / iso_gain
        e = x * full
        x = (e + np.sqrt(e) * rng.standard_normal(e.shape) + PHONE_READ_NOISE_E * rng.standard_normal(e.shape)) / full
    codes = np.round(np.clip(linear_to_srgb(np.clip(x, 0, 1)), 0, 1) * 255)
    out = np.round(np.clip(linear_to_srgb(degrade(srgb_to_linear(codes / 255.0), "demosaiced")), 0, 1) * 255)
    if denoise:
        ycc = out @ JFIF_YCC.T
        for k, sd in enumerate((NR_LUMA_PX, NR_CHROMA_PX, NR_CHROMA_PX)):
            ycc[..., k] = ndimage.gaussian_filter(ycc[..., k], sd)
        out = np.round(np.clip(ycc @ np.linalg.inv(JFIF_YCC).T, 0, 255))
    if sharpen:
        blur = np.stack([ndimage.gaussian_filter(out[..., k], USM_SIGMA_PX) for k in range(3)], -1)
        out = np.round(np.clip(out + USM_AMOUNT * (out - blur), 0, 255))
    return out.astype(np.uint8)


#: The degradations of the ground-truth sharpening check (:func:`degraded_sharpening`).
DEGRADED = ("8-bit", "JPEG 75 4:2:0", "demosaiced", "+ sensor noise", "+ unsharp mask", "+ noise + unsharp",
            "+ ISO 1600 noise", "+ ISO 1600 + denoised")


def degraded_input(rgb: np.ndarray, how: str, rng: np.random.Generator):
    """(linear RGB as read, the JPEG's coding or None) of the clean linear ``rgb`` degraded by ``how`` (one of
    :data:`DEGRADED`; the JPEG is written and read back through labrig's reader, so its noise model applies)."""
    import os
    import tempfile

    from PIL import Image as PILImage

    from labrig.imageio import linear_to_srgb

    if how == "JPEG 75 4:2:0":
        codes = np.round(np.clip(linear_to_srgb(np.clip(rgb, 0, 1)), 0, 1) * 255).astype(np.uint8)
        with tempfile.TemporaryDirectory(prefix="labrig-bench-gt-") as tmp:
            path = os.path.join(tmp, "face.jpg")
            PILImage.fromarray(codes).save(path, "JPEG", quality=75, subsampling="4:2:0")
            img = read_image(path)
        return img.rgb, img.jpeg
    if how in ("8-bit", "demosaiced"):
        return degrade(rgb, how), None
    codes = camera(rgb, noise="noise" in how or "ISO" in how, sharpen="unsharp" in how, rng=rng,
                   iso_gain=HIGH_ISO_GAIN if "ISO" in how else 1.0, denoise="denoised" in how)
    return srgb_to_linear(codes / 255.0), None


def degraded_sharpening(melanins: tuple[float, ...] = (0.6, 1.8), scale: float = 0.5, shape=(480, 600),
                        pixel_mm: float = 0.25, inputs: tuple[str, ...] = DEGRADED) -> list[dict]:
    """Issue 16, item 4: sharpening (x``scale``) on ground truth degraded as photographs are: :func:`tone_scene`'s
    face (the density model, default basis) through each of :data:`DEGRADED`, labrig's path (``prepare`` with no
    face detector, ``retouch``), the component and the plain method.

    Per row, on the true skin: PSNR of the result to the input as read (and to the clean face), the high-frequency
    gain (fine detail after / before), newly clipped pixels, the code noise labrig estimated against the true one
    (sd of the input's codes less the clean codes, on the skin), and per channel R, G, B the delivered transfer on
    a box inside the face (as :func:`jpeg_sharpening`: ``f_sn`` the last band, cycles/mm, up to which the input's
    signal there is above 4x the *true* noise's power, the input less the clean, per band; ``err`` the median
    |delivered / nominal - 1| up to it), measured where each method makes its change: on the density less b_M c_M
    for the components, on linear light for plain; ``bands``: per channel the 12 bands' centres (cycles/mm), delivered
    and nominal transfers; ``notes``: prepare's notes. Returns the rows."""
    from labrig.analysis.channel_psf import as_transfers
    from labrig.analysis.skin_edit import MAX_GAIN
    from labrig.imageio import linear_to_srgb
    from labrig.retouch import basis_matrix, prepare, retouch

    src = parse_psf_spec(photos.SOURCE_PSF)
    tgt = src.scaled(scale)
    s_tr, t_tr = as_transfers(src), as_transfers(tgt)
    h, w = shape
    box = (slice(h // 3, 2 * h // 3), slice(w // 2 - w // 8, w // 2 + w // 8))  # inside the face's ellipse
    rows = []
    for m in melanins:
        clean, truth = tone_scene(m, np.random.default_rng(int(10 * m)), shape)
        c_clean = photos.codes8(clean)
        v_clean = linear_to_srgb(np.clip(clean, 0, 1)) * 255  # the clean face's codes before rounding
        for how in inputs:
            x, jpeg = degraded_input(clean, how, np.random.default_rng(7))
            c0 = photos.codes8(x)
            true_sd = np.std((np.round(linear_to_srgb(np.clip(x, 0, 1)) * 255) - v_clean)[truth], axis=0)
            for method in ("components", "plain"):
                prep = prepare(x, "srgb8", method=method, pixel_mm=pixel_mm, faces=(), jpeg=jpeg,
                               chroma_subsampling="4:2:0" if jpeg is not None else None)
                t0 = time.perf_counter()
                y = retouch(prep, src, tgt, pixel_mm).image
                dt = time.perf_counter() - t0
                cy = photos.codes8(y)
                white = prep.skin.white
                with np.errstate(divide="ignore", invalid="ignore"):
                    d_in, d_out, d_cl = (-np.log(np.clip(a, 1e-6, None) / white) for a in (x, y, clean))
                cells, bands = [], []
                b = None if prep.basis is None else basis_matrix(prep.basis)
                for k in range(3):
                    if b is None:  # the plain method changes linear light, per channel: its transfer is there
                        v_in, v_out, v_cl = x[..., k], y[..., k], clean[..., k]
                    else:
                        inv0 = np.linalg.inv(b)[0]
                        cm_in = np.tensordot(d_in, inv0, axes=([2], [0]))
                        v_in = d_in[..., k] - b[k, 0] * cm_in
                        v_out = d_out[..., k] - b[k, 0] * cm_in  # melanin is left as it was
                        v_cl = d_cl[..., k] - b[k, 0] * np.tensordot(d_cl, inv0, axes=([2], [0]))
                    f, p_in, _, cross = _bands(v_in[box], v_out[box], 12)
                    _, n_pw, _, _ = _bands(v_in[box] - v_cl[box], v_in[box], 12)
                    f_mm = f / pixel_mm
                    nominal = _band_nominal(v_in[box], lambda fp, k=k: np.minimum(  # type: ignore[misc]
                        t_tr[k](fp / pixel_mm) / s_tr[k](fp / pixel_mm), MAX_GAIN), 12)
                    delivered = cross / p_in
                    above = p_in > 5.0 * n_pw
                    last = int(np.argmin(above)) if not above.all() else len(f)
                    err = float(np.median(np.abs(delivered[:last] / nominal[:last] - 1))) if last else float("nan")
                    cells.append((float(f_mm[last - 1]) if last else 0.0, err))
                    bands.append((tuple(float(v) for v in f_mm), tuple(float(v) for v in delivered),
                                  tuple(float(v) for v in nominal)))
                rows.append({
                    "melanin": m, "input": how, "method": method,
                    "basis": None if prep.basis is None else prep.basis.source,
                    "psnr": photos.psnr(cy[truth], c0[truth]), "psnr_clean": photos.psnr(cy[truth], c_clean[truth]),
                    "hf": photos.fine_detail(cy, truth) / photos.fine_detail(c0, truth),
                    "clip": float(np.mean(np.any(y > 1, 2) & ~np.any(x >= 1, 2) | np.any(y < 0, 2))),
                    "sigma_est": float(np.mean(prep.code_sigma)), "sigma_true": float(np.mean(true_sd)),
                    "transfer": cells, "bands": bands, "notes": prep.notes, "time": dt})
    return rows


def degraded_ground_truth() -> None:
    """Print :func:`degraded_sharpening`'s rows, and whether the component method is wilder than plain anywhere."""
    print("\nSharpening (Skin1 dipole x0.5, 0.25 mm/px) on ground truth degraded as photographs are: the density-model "
          "face, no face detector")
    head = (f"{'mel':>4} {'input':<22} {'method':<10} {'PSNR':>6} {'clean':>6} {'HF gain':>7} {'clip':>6} "
            f"{'sd est/true':>11}  " + "  ".join(f"{ch} f_sn/err " for ch in "RGB") + f"{'wilder':>7}")
    print(head)
    print("-" * len(head))
    rows = degraded_sharpening()
    for i, r in enumerate(rows):
        wild = ""
        if r["method"] == "components":
            p = rows[i + 1]
            wild = "yes" if (r["psnr"] < p["psnr"] or r["hf"] > p["hf"] or r["clip"] > p["clip"]) else "no"
        print(f"{r['melanin']:4.1f} {r['input']:<22} {r['method']:<10} {r['psnr']:5.1f}dB {r['psnr_clean']:5.1f}dB "
              f"{r['hf']:7.3f} {100 * r['clip']:5.2f}% {r['sigma_est']:5.2f}/{r['sigma_true']:5.2f}  "
              + "  ".join(f"{f:4.2f}/{e:5.3f}" for f, e in r["transfer"]) + f"{wild:>7}")
    print("\nPSNR: the face after x0.5 against the input as read (clean: against the undegraded face); sd: code noise "
          "labrig estimated / the input's codes less the clean ones (mean of R, G, B); f_sn: cycles/mm up to which the "
          "face's signal is above 4x the true noise; err: median relative departure of the delivered transfer from the "
          "nominal there (components: density less b_M c_M; plain: linear light); wilder: the component method below plain in PSNR, above it in HF gain or clipping.")


def noise_estimates(melanin: float = 0.6, shape=(480, 600)) -> None:
    """Issue 16, item 4: what the white noise estimate reads on the degraded face and on the two portraits, per
    channel (codes): ``estimate_code_sigma`` (labrig's reading where no JPEG model applies and no mosaic shows; where
    one shows, labrig reads the Bayer model's column), the same operator on the 2x2-binned image times 2
    (a per-band reading one octave down: equal for white noise), and its largest reading over the four 2x2 lattice
    phases (a mosaic shows as one phase above the others), the bilinear Bayer model's (``bayer_raw_sigma``: the
    mosaic found, the raw noise read on each channel's own lattice, eq. (2)'s per-pixel noise with the rounding; nan
    where no mosaic shows), against the true noise (the degraded input less the same path without noise, or the
    input less the clean face's unrounded codes)."""
    from scipy import ndimage

    from labrig.analysis import photo_noise
    from labrig.imageio import linear_to_srgb
    from labrig.retouch import prepare

    def binned(v: np.ndarray) -> np.ndarray:
        h, w = v.shape[0] // 2 * 2, v.shape[1] // 2 * 2
        return v[:h, :w].reshape(h // 2, 2, w // 2, 2, -1).mean(axis=(1, 3))

    def readings(c: np.ndarray, where: np.ndarray) -> list[np.ndarray]:
        plain = photo_noise.estimate_code_sigma(c, where)
        two = 2.0 * photo_noise.estimate_code_sigma(binned(c), binned(where[..., None].astype(float))[..., 0] >= 1)
        inner = ndimage.binary_erosion(where, iterations=1)
        phase = np.array([max(float(np.median(r[i::2, j::2][inner[i::2, j::2]])) for i in (0, 1) for j in (0, 1))
                          for r in (np.abs(ndimage.convolve(c[..., k], photo_noise._IMMERKAER, mode="reflect"))
                                    for k in range(3))]) / (0.6745 * 6.0)
        bayer = photo_noise.bayer_raw_sigma(c, where)  # the mosaic's signature, then eq. (2) per pixel
        mosaic = np.full(3, np.nan) if bayer is None else np.sqrt(bayer.pixel_sigma() ** 2 + 1.0 / 12.0)
        return [plain, two, phase, mosaic]

    def codes(x: np.ndarray) -> np.ndarray:
        return np.round(linear_to_srgb(np.clip(x, 0, 1)) * 255)

    print(f"\nThe white noise estimate on degraded input (codes, R G B; the density-model face, melanin {melanin:g}) "
          "and on the portraits")
    print(f"{'input':<24} {'white':>17} {'2x2 binned x2':>17} {'max over phases':>17} {'Bayer model':>17} "
          f"{'true noise':>17}")
    fmt = lambda v: " ".join(f"{a:5.2f}" for a in v)  # noqa: E731
    clean, truth = tone_scene(melanin, np.random.default_rng(int(10 * melanin)), shape)
    v_clean = linear_to_srgb(np.clip(clean, 0, 1)) * 255
    quiet = {"+ sensor noise": "demosaiced", "+ noise + unsharp": "+ unsharp mask"}
    for how in DEGRADED:
        x, _ = degraded_input(clean, how, np.random.default_rng(7))
        c = codes(x)
        if "ISO" in how:
            ref = srgb_to_linear(camera(clean, noise=False, sharpen=False, rng=np.random.default_rng(7),
                                        denoise="denoised" in how) / 255.0)
            true = np.std((c - codes(ref))[truth], axis=0)
        elif how in quiet:
            true = np.std((c - codes(degraded_input(clean, quiet[how], np.random.default_rng(7))[0]))[truth], axis=0)
        else:
            true = np.std((c - v_clean)[truth], axis=0)
        print(f"{how:<24} " + " ".join(f"{fmt(v):>17}" for v in readings(c, truth)) + f" {fmt(true):>17}")
    for name in photos.available():
        img = read_image(photos.photo_path(name))  # type: ignore[arg-type]
        prep = prepare(img.rgb, img.encoding, method="plain", pixel_mm=photos.PIXEL_MM)
        print(f"{name:<24} " + " ".join(f"{fmt(v):>17}" for v in readings(codes(img.rgb), prep.skin.weight >= 1.0))
              + f" {'?':>17}")
    print("\ntrue noise: the input less the same path without the sensor noise (rows with noise), else less the clean "
          "face's unrounded codes (so for JPEG and the demosaic: their error). Immerkaer's reading is quantized in "
          "steps of 1/(0.6745 x 6) = 0.247 code on integer codes (a median of integers).")


def conserving_change(q: np.ndarray, weight: np.ndarray, kernels: list[np.ndarray], pad: int) -> list[np.ndarray]:
    """The PSF change of a linear map ``q`` (h, w) with a reflecting skin edge, per channel kernel (rfft2 grids of
    the frame padded by ``pad``): ``out(x) = q(x) + sum_x' K(x - x') w(x') (q(x') - q(x))
    = K*(w q) + q (1 - K*w)``. Skin pixels exchange light pairwise (x gains K(x - x') w(x) w(x') (q(x') - q(x))
    and x' loses the same, K symmetric), so ``sum w (out - q)`` is 0 and the blend ``in + w (out - in)`` moves
    light only between skin pixels: none leaves into the backdrop and none comes from it (docs/physics.md,
    section 7, "The face's mean colour at x2"). A reference for the decomposition, FFT with reflected padding."""
    def conv(a: np.ndarray, kgrid: np.ndarray) -> np.ndarray:
        ap = np.pad(a, pad, mode="reflect")
        return np.fft.irfft2(np.fft.rfft2(ap) * kgrid, s=ap.shape)[pad:-pad, pad:-pad]

    return [conv(weight * q, kg) + q * (1.0 - conv(weight, kg)) for kg in kernels]


def shift_rows(x: np.ndarray, weight: np.ndarray, face: np.ndarray, basis: np.ndarray, white: np.ndarray,
               source, target, pixel_mm: float, noise=None, pad: int = 200) -> dict[str, np.ndarray]:
    """Issue 16, item 8: the face's mean shift at the change ``source -> target`` (per channel R, G, B: mean of the
    output over ``face`` / mean of the input - 1) taken apart. ``x`` linear (h, w, 3), ``weight`` the skin map, both
    cropped to the skin's box; ``face`` a bool region of it. Rows:

    - ``labrig``: edit_skin as it is (fill, change, the skin's weighted mean restored by one gain per channel, blend);
    - ``no mean gain``: the same without that gain (what the change itself moves);
    - ``shading only`` / ``hemoglobin only``: the other map held at its skin mean in the separation (its change is
      then the identity), with the gain;
    - ``surround as is``: no fill, the box's own pixels around the skin (hair, backdrop), with the gain;
    - ``reflecting, maps``: :func:`conserving_change` of h and s per channel, their product as labrig forms it, no
      gain; ``reflecting, h s``: of their product; ``reflecting, diffuse``: of the diffuse itself (the plain method
      with a reflecting edge: the light of the image is conserved exactly).
    """
    from labrig.analysis.channel_psf import as_transfers
    from labrig.analysis.fill import push_pull_fill
    from labrig.analysis.skin_edit import capped_targets, edit_skin
    from labrig.analysis.translucency import Components

    wb = np.where(np.all(x > 0, axis=2), weight, 0.0)
    tgt = capped_targets(source, target, 2.0)
    s_tr, t_tr = as_transfers(source), as_transfers(tgt)
    hh, ww = wb.shape
    fr = np.hypot(np.fft.fftfreq(hh + 2 * pad)[:, None], np.fft.rfftfreq(ww + 2 * pad)[None, :]) / pixel_mm
    kernels = [t_tr[k](fr) / s_tr[k](fr) for k in range(3)]  # a blur: r = H_t / H_s exactly (section 7)

    def shift(out: np.ndarray) -> np.ndarray:
        return out[face].mean(axis=0) / x[face].mean(axis=0) - 1.0

    def blend(e: np.ndarray, gain: bool) -> np.ndarray:
        if gain:
            e = e * (np.einsum("hw,hwc->c", wb, x) / np.einsum("hw,hwc->c", wb, e))
        return x + wb[..., None] * (e - x)

    jpeg = noise if hasattr(noise, "map_spectrum") else None  # a JPEG's noise per frequency, as retouch passes it
    rows = {"labrig": shift(edit_skin(x, wb, source, target, pixel_mm, basis=basis, white=white, margin=0,
                                      density_noise=None if jpeg is not None else noise, jpeg_noise=jpeg).image)}
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -np.log(np.where(wb[..., None] > 0, x, 1.0) / white)
    inv = np.linalg.inv(basis)
    c = push_pull_fill(np.moveaxis(np.tensordot(d, inv.T, axes=1), -1, 0), wb)
    filled = white * np.exp(-np.moveaxis(np.tensordot(basis, c, axes=1), 0, -1))

    def change(cf: np.ndarray, img: np.ndarray) -> np.ndarray:
        return np.asarray(change_translucency(img, None, Components(cf[0], cf[1], cf[2], basis), source, tgt,
                                              pixel_mm, white=white, noise=noise).image)

    e = change(c, filled)
    rows["no mean gain"] = shift(blend(e, False))
    for label, j in (("shading only", 1), ("hemoglobin only", 2)):
        cj = c.copy()
        cj[j] = float(np.sum(wb * c[j]) / np.sum(wb))
        rows[label] = shift(blend(change(cj, filled), True))
    xr = np.clip(x, 1e-4, None)
    craw = np.moveaxis(np.tensordot(-np.log(xr / white), inv.T, axes=1), -1, 0)
    rows["surround as is"] = shift(blend(change(craw, xr), True))
    h = [np.exp(-basis[k, 1] * c[1]) for k in range(3)]
    s = np.exp(-c[2])
    ts = conserving_change(s, wb, kernels, pad)
    rows["reflecting, maps"] = shift(blend(np.stack(
        [filled[..., k] * conserving_change(h[k], wb, [kernels[k]], pad)[0] / h[k] * ts[k] / s for k in range(3)],
        -1), False))
    rows["reflecting, h s"] = shift(blend(np.stack(
        [filled[..., k] * conserving_change(h[k] * s, wb, [kernels[k]], pad)[0] / (h[k] * s) for k in range(3)],
        -1), False))
    rows["reflecting, diffuse"] = shift(blend(np.stack(
        [conserving_change(filled[..., k], wb, [kernels[k]], pad)[0] for k in range(3)], -1), False))
    return rows


def shift_decomposition(names: tuple[str, ...] = ("astronaut", "grace_hopper"),
                        scales: tuple[float, ...] = (0.25, 0.5, 1.5)) -> None:
    """Issue 16, item 8: what moves the face's mean colour at x2 (:func:`shift_rows`), per photograph and pixel scale
    (the image's ICA-or-default basis and skin map as labrig translucency makes them)."""
    from labrig.analysis.skin_edit import regularization_noise, skin_bbox
    from labrig.retouch import basis_matrix, prepare

    print("\nThe face's mean shift at x2 taken apart (%, R G B; docs/physics.md section 7): labrig's path, its parts, "
          "and the change with a reflecting skin edge")
    for name in names:
        if name not in photos.available():
            continue
        photo = photos.PHOTOS[name]
        img = read_image(photos.photo_path(name))  # type: ignore[arg-type]
        x = img.rgb
        face = photos.region_mask(x.shape[:2], photo.face, cut=photo.face_cut)
        src = parse_psf_spec(photos.SOURCE_PSF)
        for p in scales:
            prep = prepare(x, img.encoding, method="components", pixel_mm=p, jpeg=getattr(img, "jpeg", None))
            assert prep.basis is not None
            w = np.asarray(prep.skin.weight, dtype=np.float64)
            r0, r1, c0, c1 = box = skin_bbox(w, 8)
            usable = (w[r0:r1, c0:c1] > 0) & np.all(x[r0:r1, c0:c1] > 0, axis=2)
            noise, _ = regularization_noise(prep.density_noise, box, usable, prep.jpeg_noise)
            rows = shift_rows(x[r0:r1, c0:c1], w[r0:r1, c0:c1], face[r0:r1, c0:c1], basis_matrix(prep.basis),
                              prep.skin.white, src, src.scaled(2.0), p, noise=noise)
            print(f"  {name} at {p:g} mm/px")
            for label, v in rows.items():
                print(f"    {label:<20} " + " ".join(f"{100 * a:+6.2f}" for a in v))


def main() -> None:
    real_photographs()
    shift_decomposition()
    degraded_ground_truth()
    noise_estimates()
    jpeg_sharpening()
    jpeg_speed()
    tones()
    sim_tones()


if __name__ == "__main__":
    main()
