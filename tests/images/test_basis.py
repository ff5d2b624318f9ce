"""One basis policy (labrig.analysis.basis.choose_basis), used by the demo, the CLI and the app."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis import separation, translucency
from labrig.analysis.basis import (
    DEFAULT_HEMOGLOBIN_RGB,
    DEFAULT_MELANIN_RGB,
    MAX_ICA_SCORE_DEG,
    choose_basis,
)


class _Est:
    def __init__(self, bm, bh, score, physical):
        self.B = np.column_stack([bm, bh, np.ones(3)])
        self.score = score
        self.diagnostics = {"physical": physical}


ICA_M, ICA_H = np.array([0.5, 0.4, 0.77]), np.array([0.3, 0.7, 0.65])


def test_the_defaults_are_defined_once_and_agree_everywhere():
    np.testing.assert_allclose(separation.DEFAULT_MELANIN, np.array(DEFAULT_MELANIN_RGB) / np.linalg.norm(DEFAULT_MELANIN_RGB))
    np.testing.assert_array_equal(translucency.B_DEFAULT[:, 0], DEFAULT_MELANIN_RGB)
    np.testing.assert_array_equal(translucency.B_DEFAULT[:, 1], DEFAULT_HEMOGLOBIN_RGB)
    from labrig.sim.config import SkinConfig

    # The simulated world's own vectors differ from the defaults by at least 5 degrees (issue 16, item 5), so a
    # separation that falls back to the defaults shows as an error against the world's truth.
    for world, default in ((SkinConfig().b_melanin, DEFAULT_MELANIN_RGB),
                           (SkinConfig().b_hemoglobin, DEFAULT_HEMOGLOBIN_RGB)):
        cos = np.dot(world, default) / np.linalg.norm(world) / np.linalg.norm(default)
        assert np.degrees(np.arccos(cos)) >= 5.0
        assert np.linalg.norm(world) == pytest.approx(1.0, abs=1e-3) and min(world) > 0


@pytest.mark.parametrize(("score", "physical", "source", "words"), [
    (0.3, True, "ica", "physical, score 0.3 deg"),
    (MAX_ICA_SCORE_DEG, True, "ica", "<= 1 deg"),
    (1.5, True, "default", "exceeds 1 deg"),
    (float("nan"), True, "default", "exceeds"),
    (0.3, False, "default", "unphysical"),
])
def test_ica_is_used_only_when_physical_and_well_determined(score, physical, source, words):
    choice = choose_basis(_Est(ICA_M, ICA_H, score, physical))
    assert choice.source == source and words in choice.reason
    want = ICA_M / np.linalg.norm(ICA_M) if source == "ica" else separation.DEFAULT_MELANIN
    np.testing.assert_allclose(choice.melanin, want)
    assert choice.describe().startswith("ICA" if source == "ica" else "default")


def test_no_estimate_says_why():
    assert "ICA failed (too few pixels)" in choose_basis(None, failure="too few pixels").reason
    assert choose_basis(None).source == "default"
