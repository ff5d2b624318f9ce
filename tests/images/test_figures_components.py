"""The component-maps figure renders (Agg, in memory) with the expected panels."""

from __future__ import annotations

import io

import numpy as np
import pytest

from labrig.analysis import separation as sep
from labrig.errors import InputError
from labrig.ui.figures_components import components_figure


def test_components_figure_renders_in_memory():
    rng = np.random.default_rng(0)
    c = np.stack([0.3 + 0.07 * rng.laplace(size=(80, 90)), 0.3 + 0.17 * rng.uniform(-1, 1, (80, 90)),
                  np.full((80, 90), 0.2)], -1)
    B = sep.basis_matrix(sep.DEFAULT_MELANIN, sep.DEFAULT_HEMOGLOBIN)
    d = c @ B.T
    mask = np.ones((80, 90), bool)
    mask[:5] = False
    res = sep.separate(d, mask=mask, min_region_pixels=500)
    fig = components_figure(res, image_rgb=np.exp(-d))
    image_axes = [ax for ax in fig.axes if ax.images]
    assert [ax.get_title() for ax in image_axes] == ["image", "melanin", "hemoglobin", "shading"]
    assert "score" in fig._suptitle.get_text()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    assert buf.getvalue()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError, match="image_rgb"):
        components_figure(res, image_rgb=np.ones((3, 3, 3)))
