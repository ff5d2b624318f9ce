"""Radial point-spread-function (PSF) models of subsurface scattering.

A PSF model gives the diffuse reflectance ``R(r)`` around a point of incident light, in 1/mm^2 per unit
incident power: its plane integral ``2*pi*int R(r) r dr`` is the total diffuse reflectance. Every model
also gives the normalized 2-D Fourier transform (``H(0) = 1``, frequency in cycles/mm) and a pixel
kernel for the translucency tools.

Models (``get_model(name, **settings)``):

``"dipole"``
    Diffusion dipole with refractive-index mismatch (Farrell, Patterson & Wilson 1992; Jensen et al.
    2001). Parameters ``(mua, musp)`` in 1/mm. Settings ``n`` (sample index, ambient 1), ``beam_waist_mm``.
``"multipole"``
    Thin-slab multipole (Donner & Jensen 2005). Parameters ``(mua, musp)``; settings ``n``,
    ``thickness_mm``, ``n_pairs``, ``beam_waist_mm``.
``"sog"``
    Sum of Gaussians with the d'Eon & Luebke (2007) skin table as fixed weights and variances per
    channel. Parameters ``(Rd, scale)``: the total reflectance and a factor on every Gaussian's *width*
    (variances scale by ``scale**2``). Settings ``channel`` ("R", "G", "B"), optional ``weights`` and
    ``variances_mm2`` overriding the table, ``beam_waist_mm``.
``"normalized_diffusion"``
    Christensen & Burley (2015). Parameters ``(A, ell_mm)`` where ``ell_mm`` is the shape length
    ``l/s`` of the paper (the paper's ``l`` and ``s`` enter only through their ratio).
``"exponential"``
    Empirical exponential tail ``R = A exp(-r/ell)/(2 pi ell^2)``. Parameters ``(A, ell_mm)``.
``"kienle_patterson"``
    Fluence-plus-flux diffusion (Kienle & Patterson 1997), :mod:`labrig.analysis.psf_kp`. Parameters
    ``(mua, musp)``; settings ``n``, ``beam_waist_mm``.
``"mc"``
    Exact transport: one Monte Carlo run per (g, n) scaled to any (mua, musp),
    :mod:`labrig.analysis.psf_mc`. Parameters ``(mua, musp)``; settings ``g``, ``n``, ``detection``
    ("camera" or "flux"), ``table`` ("fit" or "world"), ``beam_waist_mm``.

Every model accepts ``beam_waist_mm``: the 1/e^2 intensity radius ``w`` of a Gaussian laser beam the
pencil-beam response is convolved with. In the frequency domain this multiplies the transfer function
by ``exp(-pi^2 w^2 f^2 / 2)``; in profile space it is evaluated by a radial Gaussian convolution
(quadrature with the exponentially scaled Bessel function ``i0e``).

Shapes: ``theta`` has shape ``(k,)`` for one parameter vector or ``(..., k)`` for an ensemble;
``r_mm`` and ``f_per_mm`` have shape ``(m,)`` (or any shape for ``transfer``); results have shape
``(..., m)``.

References
----------
.. [1] T. J. Farrell, M. S. Patterson, B. Wilson, "A diffusion theory model of spatially resolved,
   steady-state diffuse reflectance ...", Med. Phys. 19:879 (1992).
.. [2] H. W. Jensen, S. R. Marschner, M. Levoy, P. Hanrahan, "A practical model for subsurface light
   transport", SIGGRAPH 2001.
.. [3] C. Donner, H. W. Jensen, "Light diffusion in multi-layered translucent materials", SIGGRAPH 2005.
.. [4] E. d'Eon, D. Luebke, "Advanced techniques for realistic real-time skin rendering", GPU Gems 3,
   ch. 14 (2007).
.. [5] P. H. Christensen, B. Burley, "Approximate reflectance profiles for efficient subsurface
   scattering", Pixar Technical Memo 15-04 (2015).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

# the models live in their modules (base, diffusion, empirical shapes; Kienle-Patterson and Monte Carlo
# below, loaded on first use); every name stays importable from here
from labrig.analysis.psf_base import PSFModel, check_pixel
from labrig.analysis.psf_base import _check_energy as _check_energy  # private helpers other modules use
from labrig.analysis.psf_base import check_index as check_index
from labrig.analysis.psf_base import gauss_legendre as gauss_legendre
from labrig.analysis.psf_diffusion import (
    DipoleModel,
    MultipoleModel,
    dipole_A,
    dipole_total,
    fresnel_fdr,
    invert_dipole,
)
from labrig.analysis.psf_diffusion import _PoleModel as _PoleModel
from labrig.analysis.psf_shapes import (
    SOG_VARIANCES_MM2,
    SOG_WEIGHTS,
    ExponentialModel,
    NormalizedDiffusionModel,
    SumOfGaussiansModel,
)
from labrig.errors import InputError

__all__ = [
    "PSFModel",
    "DipoleModel",
    "MultipoleModel",
    "SumOfGaussiansModel",
    "NormalizedDiffusionModel",
    "ExponentialModel",
    "get_model",
    "model_names",
    "transfer_grid",
    "fresnel_fdr",
    "dipole_A",
    "dipole_total",
    "invert_dipole",
    "SOG_VARIANCES_MM2",
    "SOG_WEIGHTS",
]

def _kienle_patterson(**settings: Any) -> PSFModel:
    from labrig.analysis.psf_kp import KienlePattersonModel  # its own module (imports this one)

    return KienlePattersonModel(**settings)


def _mc(**settings: Any) -> PSFModel:
    from labrig.analysis.psf_mc import MCTransportModel  # its own module (imports this one)

    return MCTransportModel(**settings)


_MODELS: dict[str, Callable[..., PSFModel]] = {
    "dipole": DipoleModel,
    "multipole": MultipoleModel,
    "sog": SumOfGaussiansModel,
    "normalized_diffusion": NormalizedDiffusionModel,
    "exponential": ExponentialModel,
    "kienle_patterson": _kienle_patterson,  # fluence + flux diffusion (analysis/psf_kp.py)
    "mc": _mc,  # exact transport by scaling one Monte Carlo run per (g, n) (analysis/psf_mc.py)
}


def __getattr__(name: str) -> Any:  # the models of the split-off modules, importable from here too
    if name == "KienlePattersonModel":
        from labrig.analysis.psf_kp import KienlePattersonModel

        return KienlePattersonModel
    if name == "MCTransportModel":
        from labrig.analysis.psf_mc import MCTransportModel

        return MCTransportModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def model_names() -> tuple[str, ...]:
    """Names accepted by :func:`get_model`."""
    return tuple(_MODELS)


def get_model(name: str, **settings: Any) -> PSFModel:
    """Make a PSF model by name.

    Parameters
    ----------
    name : one of :func:`model_names` ("dipole", "multipole", "sog", "normalized_diffusion", "exponential",
        "kienle_patterson", "mc").
    **settings : the model's settings (``n``, ``beam_waist_mm``, ``thickness_mm``, ``channel``, ...).

    Returns
    -------
    PSFModel
    """
    try:
        cls = _MODELS[name]
    except KeyError:
        raise InputError(f"unknown PSF model {name!r}; choose one of {', '.join(_MODELS)}",
                         name="name") from None
    try:
        return cls(**settings)
    except TypeError as err:
        raise InputError(f"bad settings for model {name!r}: {err}", name="settings") from err


def transfer_grid(model: PSFModel, theta: ArrayLike, shape: tuple[int, int], pixel_mm: float, *,
                  rfft: bool = True) -> np.ndarray:
    """Transfer function H of the (continuous) PSF on the FFT frequency grid of an image.

    Parameters
    ----------
    model : the PSF model.
    theta : (k,) parameters.
    shape : (ny, nx) image shape in pixels.
    pixel_mm : pixel pitch on the sample in mm.
    rfft : True for the ``np.fft.rfft2`` layout (ny, nx//2 + 1), False for ``np.fft.fft2`` (ny, nx).

    Returns
    -------
    float64 array of H(|f|), H = 1 at the zero frequency.
    """
    p = check_pixel(pixel_mm)
    try:
        ny, nx = (int(shape[0]), int(shape[1]))
    except (TypeError, ValueError, IndexError) as err:
        raise InputError(f"shape must be (ny, nx), got {shape!r}", name="shape") from err
    if ny < 1 or nx < 1 or len(shape) != 2:
        raise InputError(f"shape must be two positive sizes (ny, nx), got {shape!r}", name="shape")
    fy = np.fft.fftfreq(ny, d=p)
    fx = np.fft.rfftfreq(nx, d=p) if rfft else np.fft.fftfreq(nx, d=p)
    f = np.hypot(fy[:, None], fx[None, :])
    t = model.check_theta(theta)
    if t.ndim != 1:
        raise InputError("transfer_grid takes one parameter vector (k,)", name="theta")
    return np.asarray(model.transfer(f, t), dtype=np.float64)
