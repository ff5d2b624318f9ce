"""The demo's section 4: the face's translucency change with its own fitted PSF (and its uncertainty), and
section 4b: the README's command on a shipped portrait."""

from __future__ import annotations

import os
from types import SimpleNamespace
from typing import Any

import numpy as np

from labrig.errors import ArchiveError
from labrig.ui.plotting import display_srgb, pyplot

#: Mean-free-path factors of the face's translucency change: more translucent, less translucent.
FACE_SCALES = (2.0, 0.5)

# ----------------------------------------------------------------------------------------------------------
# 4. the face


def face_targets(src: Any) -> dict[float, Any]:
    """The target PSFs of the face's translucency change: its own PSF with the mean free path times each of
    :data:`FACE_SCALES`."""
    return {k: src.scaled(k) for k in FACE_SCALES}


def face_uncertainty(session: Any, prep: Any, src: Any, pixel_mm: float, scale: float) -> np.ndarray | None:
    """The per-pixel sd of the face's x``scale`` edit from the skin fit's posterior (as ``labrig translucency
    --uncertainty`` computes it), or None when the fits hold no chain."""
    from labrig.analysis.edit_uncertainty import result_sd
    from labrig.psf_archive import posterior_covariances
    from labrig.retouch import retouch

    try:
        covs = posterior_covariances(session, "skin", src.model)
    except ArchiveError:
        return None
    sd, _ = result_sd(lambda s, t: retouch(prep, s, t, pixel_mm).image, src, covs, lambda s: s.scaled(scale))
    return sd


def basis_angles(sep_ica: Any, truth: Any) -> list[list[Any]]:
    """Angles (deg) between the ICA pigment vectors and the simulated skin's true ones (sign ignored)."""
    skin = truth.sample("skin").skin
    out = []
    for label, est, true in (("ICA melanin", sep_ica.B[:, 0], skin.b_melanin),
                             ("ICA hemoglobin", sep_ica.B[:, 1], skin.b_hemoglobin)):
        t = np.asarray(true) / np.linalg.norm(true)
        e = est / np.linalg.norm(est)
        out.append([f"{label}: angle to the true vector (deg)", float(np.degrees(np.arccos(np.clip(abs(e @ t), -1, 1))))])
    return out


def separation_rows(sep_ica: Any, choice: Any, truth: Any) -> list[list[Any]]:
    """The pigment separation's table: the ICA score and vectors, the basis used and why, and with a
    simulated world the angles to the true vectors."""
    sep_rows: list[list[Any]] = [["ICA separation score (deg, smaller is better)", getattr(sep_ica, "score", float("nan"))],
                ["sensor noise share of the colour variance (corrected for when 1-50 %)",
                 sep_ica.diagnostics.get("noise_fraction", float("nan"))],
                ["ICA melanin vector (RGB)", np.round(sep_ica.B[:, 0], 4).tolist()],
                ["ICA hemoglobin vector (RGB)", np.round(sep_ica.B[:, 1], 4).tolist()],
                ["both ICA vectors physical (non-negative)", bool(sep_ica.diagnostics.get("physical"))],
                ["basis used for the translucency change", ("ICA" if choice.source == "ica"
                                                            else "published default vectors")
                 + f" ({choice.reason})"]]
    if truth is not None:
        sep_rows += basis_angles(sep_ica, truth)
        if choice.source != "ica":  # the basis the edit used is not the ICA one: its own error, said
            used = SimpleNamespace(B=np.column_stack([choice.melanin, choice.hemoglobin]))
            sep_rows += [[row[0].replace("ICA", "basis used,"), row[1]] for row in basis_angles(used, truth)]
    return sep_rows


def report_face(rep: Any, session: Any, specs: dict[str, Any], truth: Any, *, seed: int) -> None:
    """Section 4: the face's pigments separated, its translucency changed with its own fitted PSF."""
    from labrig.pipeline import pair_images

    rep.heading("4. Translucency change on a face")
    skin_pairs = [c for c in session.captures(kind="pair") if c.sample == "skin"]
    if not (skin_pairs and "skin" in specs):
        rep.text("No face capture with a fitted PSF in this session.")
        return
    import dataclasses

    from labrig.retouch import centred_basis, prepare, retouch
    from labrig.ui.figures_components import components_figure

    pi = pair_images(session, skin_pairs[-1], variance=True)
    # The path of `labrig translucency SESSION.h5` (labrig.retouch): the diffuse is divided by the white
    # reference (white 1), the skin map finds the skin, the basis comes from superpixels with R and B centred
    # on their tile (channels compared at one point) under the one basis policy, the edit runs on the skin.
    pi_c = pair_images(session, skin_pairs[-1], centre=True)
    from labrig.analysis.photo_noise import SensorNoise

    sensor = None if pi.diffuse_var is None else SensorNoise(pi.diffuse_var, str(pi.noise_source))
    prep = prepare(pi.diffuse, "linear16", basis="default", usable=pi.valid, pixel_mm=pi.pixel_mm, white=np.ones(3),
                   sensor=sensor)
    choice, sep_ica = centred_basis(pi_c, prep.skin.weight, rng=seed)
    prep = dataclasses.replace(prep, basis=choice)
    if sep_ica is not None:
        rep.figure(components_figure(sep_ica, image_rgb=pi_c.diffuse), "ICA pigment separation of the face: "
                   "melanin, hemoglobin and shading maps.", "components")
    src = specs["skin"]
    results = {k: retouch(prep, src, tgt, pi.pixel_mm) for k, tgt in face_targets(src).items()}
    sd = face_uncertainty(session, prep, src, pi.pixel_mm, 2.0)
    plt = pyplot()
    fig, axes = plt.subplots(1, 4 if sd is not None else 3, figsize=(14.5 if sd is not None else 11, 3.6))
    top = float(np.percentile(pi.diffuse + pi.specular, 99.5))
    for ax, img, title in zip(axes, (pi.diffuse + pi.specular, results[2.0].image + pi.specular,
                                     results[0.5].image + pi.specular),
                              ("captured", "more translucent (mfp x2)", "less translucent (mfp x0.5)"),
                              strict=False):
        ax.imshow(display_srgb(img, top))
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    caption = "The simulated face, and its translucency changed with its own fitted PSF."
    if sd is not None:
        rel = sd.mean(axis=2) / np.maximum(results[2.0].image.mean(axis=2), 1e-12)
        im = axes[3].imshow(100 * rel, cmap="magma")
        axes[3].set_title("x2: sd from the PSF posterior (%)", fontsize=9)
        axes[3].axis("off")
        fig.colorbar(im, ax=axes[3], fraction=0.046)
        caption += (" Right: the x2 result's per-pixel standard deviation from the skin fit's posterior, relative to "
                    f"the value (median {100 * float(np.median(rel)):.2g} %; `labrig translucency --uncertainty`, the "
                    "delta method through one extra edit per PSF parameter).")
    rep.figure(fig, caption, "face")
    rep.text("What the edit did (the lines `labrig translucency` prints): " + "; ".join(prep.describe()) + ".")
    if sep_ica is None:
        rep.text(f"Pigment separation: {choice.describe()}.")
        return
    rep.table(["quantity", "value"], separation_rows(sep_ica, choice, truth), caption="Pigment separation of the "
              "face (independent component "
              "analysis on the skin colour plane), against the simulated skin's true pigment vectors. The "
              "simulated skin blurs hemoglobin by the dermis' PSF (red: a diffusion length of several mm), so the density "
              "model holds only approximately: the hemoglobin direction the ICA finds is the blurred one, "
              "about 12 degrees from the absorption direction even for noise-free, co-sited colours; and were "
              "the model exact, this frame's own smooth maps would still give up to about 2 degrees "
              "noise-free and 4 with noise on some seeds (bench/separation_blur.py). The Bayer "
              "superpixels' R and B are moved to the tile centre before the split, and the sensor noise "
              "(correlated between neighbours by that move) is corrected for, so neither adds to it.")


def report_photo(rep: Any, name: str = "grace_hopper") -> dict[str, float] | None:
    """Section 4b: a real photograph that ships in an installed package (labrig.ui.photos) through the path of
    ``labrig translucency`` (labrig.retouch), with its skin map; scored on the hand-drawn regions."""
    from labrig.ui import photos

    rep.heading("4b. The same tools on a real photograph")
    path = photos.photo_path(name)
    if path is None:
        rep.text(f"Not run: {photos.PHOTOS[name].package}, which ships the photograph, is not installed.")
        return None
    from labrig.analysis.translucency import parse_psf_spec
    from labrig.imageio import read_image
    from labrig.retouch import prepare, retouch

    img = read_image(path)
    src = parse_psf_spec(photos.SOURCE_PSF)
    p = photos.PHOTOS[name].pixel_mm  # the scale its face implies (issue 16's 0.25 mm/px makes it 58 mm wide)
    prep = prepare(img.rgb, img.encoding, pixel_mm=p, chroma_subsampling=img.chroma_subsampling, jpeg=img.jpeg)
    up = retouch(prep, src, src.scaled(2.0), p)
    down = retouch(prep, src, src.scaled(0.5), p)
    photo = photos.PHOTOS[name]
    hw = img.rgb.shape[:2]
    face = photos.region_mask(hw, photo.face, cut=photo.face_cut)
    other = photos.region_mask(hw, boxes=photo.not_skin)
    c0, c_up = photos.codes8(img.rgb), photos.codes8(up.image)
    scores = {"face mean colour shift at x2 (largest channel, %)":
              100 * float(np.max(np.abs(up.image[face].mean(0) / img.rgb[face].mean(0) - 1))),
              "largest change outside the skin at x2 (8-bit levels)": float(np.max(np.abs(c_up[other] - c0[other]))),
              "pixels newly clipped at x2 (%)": 100 * float(np.mean(np.any(up.image > 1, 2) & ~np.any(img.rgb >= 1, 2))),
              "drawn face skin inside the skin map (%)": 100 * float(np.mean(prep.skin.weight[face] > 0))}
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(13, 4.2))
    skin = np.repeat(prep.skin.weight[..., None], 3, axis=2)
    for ax, im, title in zip(axes, (img.rgb, skin, up.image, down.image),
                             ("photograph", "skin map (weight)", "more translucent (x2)", "less translucent (x0.5)"),
                             strict=True):
        ax.imshow(display_srgb(im, 1.0) if im is not skin else skin)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    rep.figure(fig, f"{photo.credit}: the README's command (`labrig translucency {os.path.basename(path)} -o out.png "
                    f"--source-psf {photos.SOURCE_PSF} --pixel-mm {p} --scale 2`, and `--scale 0.5`; {p} mm per pixel: "
                    "the scale the face found implies), through the same code. Only the skin changes; every other "
                    "pixel is the input's.", "photo")
    rep.text("What the command prints: " + "; ".join(prep.describe()) + "; delivered at x0.5: "
             + ", ".join(f"{ch} {'all frequencies' if f is None else f'up to {f:.2g} cycles/mm'}"
                         for ch, f in zip("RGB", down.report["delivered_to"], strict=True)) + ".")
    rep.table(["on the regions drawn by hand", "value"], [[k, v] for k, v in scores.items()],
              caption="Scores on the hand-drawn face and non-skin regions (labrig/ui/photos.py); "
                      "`python bench/real_images.py` compares both photographs with the plain method.")
    return scores


