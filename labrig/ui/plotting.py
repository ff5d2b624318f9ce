"""What the report's figures share: a matplotlib figure without global state, pyplot on the Agg backend, and
linear RGB shown as sRGB."""

from __future__ import annotations

from typing import Any

import numpy as np


def figure(size: tuple[float, float]) -> Any:
    """A matplotlib Figure on its own Agg canvas (no pyplot state), constrained layout."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def display_srgb(img: np.ndarray, top: float | None = None) -> np.ndarray:
    """Linear RGB to a displayable sRGB image (for figures only): divided by ``top`` (default the image's own
    99.5th percentile; give the same ``top`` to panels that are to be compared on one display scale)."""
    top = float(np.percentile(img, 99.5)) if top is None else float(top)
    x = np.clip(np.nan_to_num(img / max(top, 1e-12)), 0, 1)
    # IEC 61966-2-1 (sRGB) encoding: linear below 0.0031308, else 1.055 x^(1/2.4) - 0.055
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
