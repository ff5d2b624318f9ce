"""The pigment basis: the published default vectors (defined here once) and the policy that chooses
between an ICA estimate and those defaults, used by the demo, ``labrig translucency`` and the app.

The defaults are the melanin and hemoglobin density vectors (linear RGB) of the Chiba group's public code
for Tsumura et al.'s method (docs/physics.md §2, "Density model and pigment separation").

Policy (:func:`choose_basis`): an ICA basis is used when both of its vectors are physical (no negative
component: more of an absorber cannot brighten a channel) and its score (the spread of the estimate under
resampling, degrees) is at most :data:`MAX_ICA_SCORE_DEG`; otherwise the defaults. The choice always says
which basis and why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Melanin and hemoglobin density vectors (R, G, B) as published (not normalized: each is within 1e-4 of
#: unit length).
DEFAULT_MELANIN_RGB = (0.4143, 0.3570, 0.8372)
DEFAULT_HEMOGLOBIN_RGB = (0.2988, 0.6838, 0.6657)

#: The same vectors normalized to unit length, as the separation and the JND units use them.
DEFAULT_MELANIN = np.array(DEFAULT_MELANIN_RGB) / np.linalg.norm(DEFAULT_MELANIN_RGB)
DEFAULT_HEMOGLOBIN = np.array(DEFAULT_HEMOGLOBIN_RGB) / np.linalg.norm(DEFAULT_HEMOGLOBIN_RGB)

#: An ICA basis whose score exceeds this many degrees is not used.
MAX_ICA_SCORE_DEG = 1.0


@dataclass(frozen=True)
class BasisChoice:
    """Which pigment basis to use and why."""

    melanin: np.ndarray  # unit vector, RGB
    hemoglobin: np.ndarray  # unit vector, RGB
    source: str  # "ica" or "default"
    reason: str
    score_deg: float  # the ICA estimate's score (nan without one)
    physical: bool | None  # whether the ICA vectors are physical (None without an estimate)

    def describe(self) -> str:
        bm, bh = self.melanin, self.hemoglobin
        label = {"ica": "ICA", "default": "default"}.get(self.source, "given")
        return (f"{label} basis b_M=({bm[0]:.4f},{bm[1]:.4f},{bm[2]:.4f}), "
                f"b_H=({bh[0]:.4f},{bh[1]:.4f},{bh[2]:.4f}): {self.reason}")


def _unit(v: Any) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def default_basis(reason: str = "the published default vectors were asked for") -> BasisChoice:
    return BasisChoice(_unit(DEFAULT_MELANIN_RGB), _unit(DEFAULT_HEMOGLOBIN_RGB), "default", reason,
                       float("nan"), None)


def choose_basis(estimate: Any | None, *, max_score_deg: float = MAX_ICA_SCORE_DEG,
                 failure: str | None = None) -> BasisChoice:
    """The basis to use given an ICA estimate (a :class:`labrig.analysis.separation.Separation`, or None when
    ICA was not run or failed with the message ``failure``); see the module docstring for the rule."""
    if estimate is None:
        return default_basis(f"ICA failed ({failure})" if failure else "no ICA estimate")
    score = float(getattr(estimate, "score", math.inf))
    physical = bool(estimate.diagnostics.get("physical", False))
    base = default_basis()
    if not physical:
        why = "an ICA vector has a negative component (unphysical)"
    elif not score <= max_score_deg:
        why = f"the ICA score {score:.3g} deg exceeds {max_score_deg:g} deg (the estimate is not well determined)"
    else:
        return BasisChoice(_unit(estimate.B[:, 0]), _unit(estimate.B[:, 1]), "ica",
                           f"physical, score {score:.3g} deg <= {max_score_deg:g} deg", score, True)
    return BasisChoice(base.melanin, base.hemoglobin, "default", why,
                       score, physical)
