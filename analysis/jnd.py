"""labrig's just-noticeable difference (JND) of a skin component, and the CIELAB conversion it rests on.

No published JND normalization of the pigment components exists (docs/physics.md §2); labrig defines one:
**one JND of a component is the change of that component alone (a density step along its vector) that moves
the colour of the skin by Delta E*ab = 1** in CIE 1976 L*a*b* (D65), treating linear camera RGB as linear
sRGB [1]_, [2]_. About 1 is the classic threshold; Mahy et al. 1994 (Color Res. Appl. 19:105) estimate 2.3.

:func:`jnd_density` solves for that step (bisection to machine precision) from a base colour;
:data:`DENSITY_PER_JND` holds it for a typical light skin and the default vectors, the units the maps are
shown in; :class:`JND` holds the steps up and down of the three components at one reference colour, the
units of the translucency change's edits.

References
----------
.. [1] IEC 61966-2-1:1999, "Multimedia systems and equipment - Colour measurement and management - Part
       2-1: Default RGB colour space - sRGB" (RGB to XYZ matrix, D65).
.. [2] CIE 15:2004, "Colorimetry", 3rd ed. (CIELAB, Delta E*_ab).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN, DEFAULT_MELANIN
from labrig.errors import InputError

__all__ = ["DEFAULT_SKIN_RGB", "srgb_to_lab", "jnd_density", "jnd_density_at", "DENSITY_PER_JND", "JND"]

#: Linear RGB (white = 1) of a typical light skin, about sRGB (224, 172, 150) after gamma: the base colour
#: at which :data:`DENSITY_PER_JND` is evaluated.
DEFAULT_SKIN_RGB = np.array([0.745, 0.412, 0.305])

# IEC 61966-2-1 (sRGB) linear RGB -> XYZ (D65), and the D65 white point.
_RGB2XYZ = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
_WHITE_D65 = _RGB2XYZ.sum(axis=1)


def srgb_to_lab(rgb_linear: np.ndarray) -> np.ndarray:
    """CIELAB (CIE 15:2004, eqs. 8.3-8.6) of linear sRGB values relative to white (..., 3) -> (..., 3)."""
    xyz = np.asarray(rgb_linear, dtype=np.float64) @ _RGB2XYZ.T / _WHITE_D65
    eps = (6.0 / 29.0) ** 3
    f = np.where(xyz > eps, np.cbrt(np.maximum(xyz, eps)), xyz / (3 * (6.0 / 29.0) ** 2) + 4.0 / 29.0)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def jnd_density(vector: np.ndarray, *, base_rgb: np.ndarray = DEFAULT_SKIN_RGB, delta_e: float = 1.0
                ) -> float:
    """Component change (density units) that is one just-noticeable difference: labrig's definition.

    Parameters
    ----------
    vector : array, shape (3,)
        The component's density vector (a unit pigment vector, or (1, 1, 1) for shading).
    base_rgb : array, shape (3,)
        Linear RGB (white = 1) of the colour the change starts from.
    delta_e : float
        Colour difference counted as one JND (CIE 1976 Delta E*_ab; 1.0 by default, about the classic
        threshold; Mahy et al. 1994 found about 2.3).

    Returns
    -------
    float
        ``dc > 0`` with ``|Lab(base exp(-dc v)) - Lab(base)| = delta_e`` (solved by bisection).
    """
    v = np.asarray(vector, dtype=np.float64).ravel()
    base = np.asarray(base_rgb, dtype=np.float64).ravel()
    if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.any(v):
        raise InputError(f"must be a finite non-zero RGB vector, got {vector!r}", name="vector")
    if base.shape != (3,) or not np.all((base > 0) & np.isfinite(base)):
        raise InputError(f"must be 3 positive linear RGB values, got {base_rgb!r}", name="base_rgb")
    if not (np.isfinite(delta_e) and delta_e > 0):
        raise InputError(f"must be > 0, got {delta_e!r}", name="delta_e")
    lab0 = srgb_to_lab(base)

    def de(c: float) -> float:
        return float(np.linalg.norm(srgb_to_lab(base * np.exp(-c * v)) - lab0))

    lo, hi = 0.0, 1e-3
    while de(hi) < delta_e:
        hi *= 2.0
        if hi > 100.0:
            raise InputError("no change of this component reaches delta_e", name="vector")
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if de(mid) < delta_e else (lo, mid)
    return 0.5 * (lo + hi)


def jnd_density_at(vector: Sequence[float] | np.ndarray, reference_rgb: Sequence[float] | np.ndarray, *,
                   delta_e: float = 1.0) -> float:
    """Density step along ``vector`` that changes ``reference_rgb`` by ``delta_e`` in CIELAB (Delta E*ab 1976).

    :func:`jnd_density` (the one definition), called with ``reference_rgb`` as its base colour and its
    own error for a bad reference.

    Parameters
    ----------
    vector : (3,)
        Density direction (b_M, b_H or (1,1,1)).
    reference_rgb : (3,)
        Linear RGB relative to white, in (0, 1].
    delta_e : float
        The colour difference one JND stands for (default 1).

    Returns
    -------
    float
        ``t > 0`` with ``|Lab(ref * exp(-t v)) - Lab(ref)| = delta_e``.
    """
    ref = np.asarray(reference_rgb, dtype=np.float64)
    if ref.shape != (3,) or not np.all(np.isfinite(ref)) or np.any(ref <= 0):
        raise InputError(f"reference colour must be 3 positive linear values, got {reference_rgb!r}",
                         name="reference_rgb")
    return jnd_density(np.asarray(vector, dtype=np.float64), base_rgb=ref, delta_e=delta_e)


@dataclass(frozen=True)
class JND:
    """Density per JND of each component (natural-log density units), for one reference colour.

    ``melanin``, ``hemoglobin``, ``shading`` are the steps up (more density); ``*_down`` the steps down (the
    colour difference is not symmetric in density). ``n`` JNDs are ``n`` times the step of that direction.
    """

    melanin: float
    hemoglobin: float
    shading: float
    melanin_down: float
    hemoglobin_down: float
    shading_down: float

    @classmethod
    def for_colour(cls, B: np.ndarray, reference_rgb: Sequence[float] | np.ndarray) -> JND:
        b = np.asarray(B, dtype=np.float64)
        up = [jnd_density_at(b[:, i], reference_rgb) for i in range(3)]
        down = [jnd_density_at(-b[:, i], reference_rgb) for i in range(3)]
        return cls(*up, *down)

    def density(self, component: str, n: float) -> float:
        """Density change of ``n`` JNDs (signed) of ``component``."""
        step = getattr(self, component) if n >= 0 else getattr(self, component + "_down")
        return n * step


#: labrig's JND of each component in density units (nepers): Delta E*_ab = 1 from DEFAULT_SKIN_RGB along
#: the default melanin and hemoglobin vectors, and along (1, 1, 1) for shading. Used by the translucency
#: tools to express maps and errors in JNDs.
DENSITY_PER_JND: dict[str, float] = {
    "melanin": jnd_density(DEFAULT_MELANIN),
    "hemoglobin": jnd_density(DEFAULT_HEMOGLOBIN),
    "shading": jnd_density(np.ones(3)),
}
