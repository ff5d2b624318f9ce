"""Figure of a pigment separation (matplotlib, Agg, no global pyplot state): melanin, hemoglobin and shading.

:func:`components_figure` returns a :class:`matplotlib.figure.Figure`; saving it (``fig.savefig(path)``) is
the caller's business. Maps are shown in labrig's JND units (:data:`labrig.analysis.separation.DENSITY_PER_JND`)
relative to their median, so that one colour step means about one visible difference; pixels outside the
valid mask are blank; the analysis region the basis was estimated on is outlined.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from labrig.errors import InputError
from labrig.ui.plotting import figure


def components_figure(result: Any, *, image_rgb: np.ndarray | None = None, title: str | None = None,
                      percentile: float = 99.0) -> Any:
    """Component maps of a :class:`labrig.analysis.separation.SeparationResult`.

    Parameters
    ----------
    result : SeparationResult
        From :func:`labrig.analysis.separation.separate`.
    image_rgb : float array, shape (H, W, 3), optional
        Linear image to show first (e.g. the diffuse image); displayed with a simple gamma of 1/2.2.
    title : str, optional
        Figure title; default names the score and the two pigment vectors.
    percentile : float
        Colour limits at +-this percentile of the absolute deviation from the median (valid pixels).

    Returns
    -------
    matplotlib.figure.Figure
        One panel per map (plus the image if given), each with a colour bar in JND.
    """
    from matplotlib.patches import Rectangle

    from labrig.analysis.separation import DENSITY_PER_JND

    comps = np.asarray(result.components)
    valid = np.asarray(result.valid, dtype=bool)
    if comps.ndim != 3 or comps.shape[2] != 3 or valid.shape != comps.shape[:2]:
        raise InputError(f"components {comps.shape} and valid {valid.shape} do not form a separation result",
                         name="result")
    if not valid.any():
        raise InputError("has no valid pixel to show", name="result")
    panels: list[tuple[str, np.ndarray | None]] = []
    if image_rgb is not None:
        im = np.asarray(image_rgb, dtype=np.float64)
        if im.shape != comps.shape:
            raise InputError(f"shape {im.shape} differs from the maps' {comps.shape}", name="image_rgb")
        panels.append(("image", None))
    names = ("melanin", "hemoglobin", "shading")
    panels += [(n, comps[..., k]) for k, n in enumerate(names)]
    fig = figure((3.4 * len(panels), 3.4))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, m) in zip(axes, panels, strict=True):
        if m is None:
            finite = np.where(np.isfinite(im), im, 0.0)
            scale = np.percentile(finite[valid], 99.5) or 1.0
            ax.imshow(np.clip(finite / scale, 0, 1) ** (1 / 2.2))
            ax.set_title("image", fontsize=9)
        else:
            jnd = DENSITY_PER_JND[name]
            v = (m - np.median(m[valid])) / jnd
            lim = float(np.percentile(np.abs(v[valid]), percentile)) or 1.0
            shown = np.ma.masked_array(v, mask=~valid)
            h = ax.imshow(shown, cmap="RdBu_r" if name != "shading" else "gray_r", vmin=-lim, vmax=lim)
            fig.colorbar(h, ax=ax, shrink=0.8, label=f"{name} (JND from median)")
            ax.set_title(name, fontsize=9)
        if result.region is not None:
            r = result.region
            ax.add_patch(Rectangle((r.c0 - 0.5, r.r0 - 0.5), r.c1 - r.c0, r.r1 - r.r0, fill=False,
                                   edgecolor="gold", linewidth=1.0))
        ax.axis("off")
    if title is None:
        B = np.asarray(result.B)
        score = "user basis" if result.score is None else f"score {result.score:.2f} deg"
        title = (f"{score}; b_M = {np.round(B[:, 0], 3).tolist()}, b_H = {np.round(B[:, 1], 3).tolist()}")
    fig.suptitle(title, fontsize=9)
    return fig
