"""PSF specifications per colour channel: a PSF model with R, G and B parameters (:class:`PSFSpec`), its
inline text form (:func:`parse_psf_spec`), and the per-channel transfer functions the translucency change
filters with (:func:`as_transfers`).

A spec names a :mod:`labrig.analysis.psf_models` model (or ``gaussian``) and is hashable, so its transfers
serve as kernel-cache keys. :meth:`PSFSpec.scaled` makes the target of a "lengths times k" change.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.analysis.kernels import RadialTransfer, gaussian_transfer
from labrig.errors import InputError

__all__ = ["CHANNELS", "PSFSpec", "parse_psf_spec", "as_transfers"]

#: The colour channels, in the order of every per-channel tuple.
CHANNELS = ("R", "G", "B")
_OWN_MODELS = {"gaussian": ("sigma_mm",)}


@dataclass(frozen=True)
class PSFSpec:
    """A PSF model with parameters per colour channel (hashable: used as a kernel-cache key).

    Parameters
    ----------
    model : str
        A :func:`labrig.analysis.psf_models.get_model` name, or ``"gaussian"`` (parameter ``sigma_mm``).
    theta : tuple of 3 tuples of float
        Parameters of the R, G and B channels, in the order of the model's ``param_names`` and its units
        (dipole: ``mua, musp`` in 1/mm).
    settings : tuple of (str, value) pairs
        Model settings (dipole: ``n``). ``beam_waist_mm`` is dropped when kernels are made: a kernel is the
        skin's own (pencil-beam) PSF, not the measuring beam's.
    """

    model: str
    theta: tuple[tuple[float, ...], ...]
    settings: tuple[tuple[str, Any], ...] = ()

    def param_names(self) -> tuple[str, ...]:
        if self.model in _OWN_MODELS:
            return _OWN_MODELS[self.model]
        return self._psf_model().param_names

    def _psf_model(self, drop_beam: bool = False):
        from labrig.analysis import psf_models

        st = {k: v for k, v in self.settings if not (drop_beam and k == "beam_waist_mm")}
        return psf_models.get_model(self.model, **st)

    def transfers(self) -> tuple[RadialTransfer, RadialTransfer, RadialTransfer]:
        """Normalized transfer functions of the R, G, B channels (cycles/mm)."""
        if len(self.theta) != 3:
            raise InputError(f"need parameters for 3 channels, got {len(self.theta)}", name="theta")
        if self.model == "gaussian":
            return tuple(gaussian_transfer(t[0]) for t in self.theta)  # type: ignore[return-value]
        model = self._psf_model(drop_beam=True)
        label = self.model + "".join(f":{k}={v}" for k, v in self.settings if k != "beam_waist_mm")
        out = []
        for t in self.theta:
            th = np.asarray(t, dtype=np.float64)
            model.check_theta(th)
            out.append(RadialTransfer(label, tuple(float(v) for v in t),
                                      lambda f, th=th: model.transfer(f, th)))
        return tuple(out)  # type: ignore[return-value]

    def scaled(self, k: float) -> PSFSpec:
        """The same medium with every length (the diffuse mean free path among them) multiplied by ``k``.

        Inverse lengths (``mua``, ``musp``) are divided by ``k``, lengths (``*_mm``) and width factors
        (``scale``) multiplied, totals (``A``, ``Rd``) kept: the diffusion equation is invariant under
        ``r -> k r, mu -> mu / k`` (Farrell et al. 1992, eq. 12 depends on ``mu r`` only), so
        ``H'(f) = H(k f)``.
        """
        kk = float(k)
        if not math.isfinite(kk) or kk <= 0:
            raise InputError(f"the scale factor must be a positive number, got {k!r}", name="scale")
        rule = []
        for name in self.param_names():
            if name in ("mua", "musp") or name.endswith("_per_mm"):
                rule.append(1.0 / kk)
            elif name.endswith("_mm") or name == "scale":
                rule.append(kk)
            elif name in ("A", "Rd"):
                rule.append(1.0)
            else:
                raise InputError(f"cannot scale parameter {name!r} of model {self.model!r}; give a target PSF "
                                 "explicitly instead of a scale", name="scale")
        theta = tuple(tuple(v * m for v, m in zip(t, rule, strict=True)) for t in self.theta)
        return PSFSpec(self.model, theta, self.settings)

    def to_text(self) -> str:
        """The inline form accepted by :func:`parse_psf_spec` (per channel R,G,B)."""
        parts = [self.model]
        parts += [f"{k}={v}" for k, v in self.settings]
        for i, name in enumerate(self.param_names()):
            parts.append(f"{name}=" + ",".join(f"{t[i]:.6g}" for t in self.theta))
        return ":".join(parts)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> PSFSpec:
        """Build from a JSON-like mapping.

        Accepted forms: ``{"model": "dipole", "settings": {"n": 1.4}, "params": {"mua": [r, g, b],
        "musp": [r, g, b]}}`` (a scalar applies to all channels; a value may be a fit summary
        ``{"median": x, ...}``), or ``{"model": ..., "settings": ..., "channels": {"R": {...}, "G": {...},
        "B": {...}}}`` where each channel holds ``{"params": {name: value or {"median": x}}}`` (the JSON that
        ``labrig fit-psf --profile`` prints for one channel, ``params`` or ``parameters``).
        """
        if not isinstance(data, Mapping) or "model" not in data:
            raise InputError("a PSF description needs a 'model' key", name="psf")
        model = str(data["model"])
        settings = data.get("settings", {}) or {}
        if not isinstance(settings, Mapping):
            raise InputError("'settings' must be a mapping of setting name to value", name="psf")
        spec0 = cls(model, ((),) * 3, tuple(sorted(settings.items())))
        names = spec0.param_names()

        def value(v: Any, where: str) -> float:
            if isinstance(v, Mapping):
                if "median" not in v:
                    raise InputError(f"{where}: a fit summary needs a 'median'", name="psf")
                v = v["median"]
            try:
                out = float(v)
            except (TypeError, ValueError):
                raise InputError(f"{where}: not a number: {v!r}", name="psf") from None
            if not math.isfinite(out):
                raise InputError(f"{where}: must be finite, got {v!r}", name="psf")
            return out

        per = [[0.0] * len(names) for _ in range(3)]
        if "channels" in data:
            ch = data["channels"]
            for c, cname in enumerate(CHANNELS):
                if cname not in ch:
                    raise InputError(f"'channels' lacks channel {cname!r}", name="psf")
                params = ch[cname].get("params", ch[cname].get("parameters"))
                if params is None:
                    raise InputError(f"channel {cname} has no 'params'", name="psf")
                for i, n in enumerate(names):
                    if n not in params:
                        raise InputError(f"channel {cname} lacks parameter {n!r}", name="psf")
                    per[c][i] = value(params[n], f"{cname}.{n}")
        else:
            params = data.get("params", data.get("parameters"))
            if not isinstance(params, Mapping):
                raise InputError("a PSF description needs 'params' (or 'channels')", name="psf")
            for i, n in enumerate(names):
                if n not in params:
                    raise InputError(f"missing parameter {n!r} of model {model!r}", name="psf")
                v = params[n]
                vals = list(v) if isinstance(v, list | tuple) else [v]
                vals = vals * 3 if len(vals) == 1 else vals
                if len(vals) != 3:
                    raise InputError(f"{n}: give 1 or 3 values (R,G,B), got {len(vals)}", name="psf")
                for c in range(3):
                    per[c][i] = value(vals[c], f"{n}[{CHANNELS[c]}]")
        spec = cls(model, tuple(tuple(p) for p in per), tuple(sorted(settings.items())))
        spec.transfers()  # validate the parameters against the model's bounds now
        return spec


def parse_psf_spec(text: str) -> PSFSpec:
    """Parse ``model:name=v[,v,v]:setting=v`` (per channel R,G,B), e.g. ``dipole:mua=0.03,0.17,0.48:musp=...``.

    Keys that are parameters of the model take 1 value (all channels) or 3; other keys are model settings
    (a number, or text such as ``channel=R``).
    """
    parts = [p.strip() for p in str(text).split(":") if p.strip()]
    if not parts:
        raise InputError("empty PSF specification; write e.g. dipole:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01",
                         name="psf")
    model = parts[0]
    params: dict[str, Any] = {}
    settings: dict[str, Any] = {}
    try:
        names = PSFSpec(model, ((),) * 3).param_names()
    except InputError as err:
        raise InputError(f"{err}", name="psf") from None
    for item in parts[1:]:
        if "=" not in item:
            raise InputError(f"{item!r} is not name=value", name="psf")
        k, v = (s.strip() for s in item.split("=", 1))
        if k in names:
            params[k] = v.split(",")
        else:
            try:
                settings[k] = float(v)
            except ValueError:
                settings[k] = v
    return PSFSpec.from_mapping({"model": model, "settings": settings, "params": params})


def as_transfers(psf: Any) -> tuple[RadialTransfer | None, ...]:
    """Three per-channel transfers from a :class:`PSFSpec`, one RadialTransfer (all channels), a sequence of
    three (RadialTransfer or None), or None (a delta PSF in every channel)."""
    if psf is None:
        return (None, None, None)
    if isinstance(psf, PSFSpec):
        return psf.transfers()
    if isinstance(psf, RadialTransfer):
        return (psf, psf, psf)
    try:
        seq = tuple(psf)
    except TypeError:
        raise InputError(f"not a PSF: {psf!r}; give a PSFSpec or three RadialTransfers", name="psf") from None
    if len(seq) != 3 or not all(t is None or isinstance(t, RadialTransfer) for t in seq):
        raise InputError("give three per-channel transfers (R, G, B)", name="psf")
    return seq
