"""The app's third handle: a hemoglobin direction measured by pressure blanching (issue 17, item 7).

The direction comes from ``labrig hemoglobin-reference``'s record (:func:`labrig.ui.commands.hemoglobin_ref.measure`,
docs/hemoglobin_reference.md): ``handle`` [p1, p2] in the app's plane convention (docs/app.md), the unit vector
``hemoglobin``, ``plane_angle_deg`` and ``plane_sigma_deg`` (the in-plane angle and its standard deviation),
``sigma_deg`` (the rms angle of the 3-D direction), ``snr``, ``warnings`` and, for a simulated session,
``angle_to_truth_deg``. Three ways in:

- the opened input is a session holding the blanching captures: measured when the app opens, with the command's
  defaults (the whole frame, the session's glass capture). This fails soft: a session without them, or a
  measurement that errors, gives no third handle and the reason (shown on the page);
- ``labrig app --hemoglobin-reference FILE``: a basis JSON that ``labrig hemoglobin-reference -o`` wrote (its
  ``"hemoglobin_reference"`` key), or a SESSION.h5 of the protocol, measured (a bad FILE is an error: it was asked
  for);
- the page's "open reference..." control posts a basis JSON's content (``POST /api/reference``).

The app's state does not carry it (labrig.ui.app.state is not this module's); the server holds one
:class:`Reference`, and a session's measurement is cached here by the file's path, size and time, so an app
reopened on the same session does not measure it again.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.errors import ConfigError, InputError, LabrigError

__all__ = ["RECORD_KEY", "Reference", "none", "from_session", "from_file", "from_json", "at_open"]

#: The basis file's key holding the measurement (labrig.ui.commands.hemoglobin_ref.RECORD_KEY).
RECORD_KEY = "hemoglobin_reference"
#: The handle and the vector of a record must agree this well (unit vectors' plane coordinates).
HANDLE_TOLERANCE = 1e-6

_CACHE: dict[tuple[str, int, int], Reference] = {}


@dataclass(frozen=True)
class Reference:
    """A measured hemoglobin direction (``record`` and its unit ``vector``), or why there is none (``reason``)."""

    record: dict[str, Any] | None
    reason: str | None
    source: str | None = None  # "session" (the opened input, measured), "file" (--hemoglobin-reference), "upload"
    file: str | None = None

    @property
    def vector(self) -> np.ndarray | None:
        if self.record is None:
            return None
        return np.asarray(self.record["hemoglobin"], dtype=np.float64)

    def as_dict(self) -> dict[str, Any]:
        return {"record": self.record, "reason": self.reason, "source": self.source, "file": self.file}

    def angles(self, user: np.ndarray, ica: Any, default: np.ndarray) -> dict[str, float | None] | None:
        """The reference's angle (degrees) to the user's b_H, the ICA run's (None without one) and the default."""
        v = self.vector
        if v is None:
            return None
        return {"to_user_deg": _angle(v, user), "to_ica_deg": None if ica is None else _angle(v, np.asarray(ica)),
                "to_default_deg": _angle(v, default)}


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def none(reason: str) -> Reference:
    return Reference(None, reason)


def _finite_number(v: Any, name: str, *, lo: float = -math.inf, optional: bool = False) -> float | None:
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
        raise InputError(f"must be a finite number{'' if lo == -math.inf else f' >= {lo:g}'}, got {v!r}", name=name)
    return float(v)


def check_record(rec: Any, where: str) -> dict[str, Any]:
    """A record as the app uses it: ``handle`` (two finite numbers inside the unit circle), ``plane_sigma_deg``
    (>= 0), and the unit ``hemoglobin`` vector (made from the handle by the plane convention when absent; when
    present its handle must be the record's). The other numbers are kept when they are numbers."""
    from labrig.ui.app.state import plane_from_vector, unit3, vector_from_plane

    if not isinstance(rec, dict):
        raise InputError(f'must be an object with "handle" and "plane_sigma_deg" ({where})', name=RECORD_KEY)
    h = rec.get("handle")
    if not (isinstance(h, list) and len(h) == 2):
        raise InputError(f"must be two numbers [p1, p2] on the app's plane ({where})", name=f"{RECORD_KEY}.handle")
    p = [_finite_number(x, f"{RECORD_KEY}.handle") for x in h]
    if math.hypot(p[0], p[1]) >= 1.0:  # type: ignore[arg-type]
        raise InputError(f"lies outside the unit circle: {h} ({where})", name=f"{RECORD_KEY}.handle")
    out = dict(rec)
    out["handle"] = p
    out["plane_sigma_deg"] = _finite_number(rec.get("plane_sigma_deg"), f"{RECORD_KEY}.plane_sigma_deg", lo=0.0)
    if rec.get("hemoglobin") is None:
        v = vector_from_plane(p[0], p[1])  # type: ignore[arg-type]
    else:  # kept as written (the measurement's own numbers); its handle must be the record's
        v = unit3(rec["hemoglobin"], f"{RECORD_KEY}.hemoglobin")
        q = plane_from_vector(v)
        if max(abs(q[0] - p[0]), abs(q[1] - p[1])) > HANDLE_TOLERANCE:  # type: ignore[operator]
            raise InputError(f"its handle ({q[0]:.6f}, {q[1]:.6f}) is not the record's handle {h} ({where}); "
                             "write the file again with labrig hemoglobin-reference -o", name=f"{RECORD_KEY}.hemoglobin")
    out["hemoglobin"] = [float(x) for x in v]
    for k in ("plane_angle_deg", "sigma_deg", "snr", "angle_to_truth_deg", "angle_to_default_deg"):
        if k in out:
            out[k] = _finite_number(out[k], f"{RECORD_KEY}.{k}", optional=True)
    if out.get("plane_angle_deg") is None:  # the handle's polar angle (labrig.analysis.hemoglobin_reference)
        out["plane_angle_deg"] = math.degrees(math.atan2(p[1], p[0]))  # type: ignore[arg-type]
    w = rec.get("warnings", [])
    if not (isinstance(w, list) and all(isinstance(x, str) for x in w)):
        raise InputError(f"must be a list of texts ({where})", name=f"{RECORD_KEY}.warnings")
    out["warnings"] = list(w)
    return out


def from_json(obj: Any, name: str, source: str = "upload") -> Reference:
    """A basis JSON holding ``"hemoglobin_reference"`` (what ``labrig hemoglobin-reference -o`` writes), or that
    record alone. InputError when it holds none."""
    if isinstance(obj, dict) and isinstance(obj.get(RECORD_KEY), dict):
        rec = obj[RECORD_KEY]
    elif isinstance(obj, dict) and "handle" in obj:
        rec = obj
    else:
        raise InputError(f'holds no "{RECORD_KEY}" record: write one with `labrig hemoglobin-reference '
                         'SESSION.h5 -o basis.json` (a plain basis file has no measurement to show)', name=name)
    return Reference(check_record(rec, name), None, source, name)


def _measure(path: str) -> dict[str, Any]:
    from labrig.ui.commands.hemoglobin_ref import measure

    return measure(path)["record"]


def from_session(path: str, *, strict: bool = False) -> Reference:
    """The session's blanching measured with ``labrig hemoglobin-reference``'s defaults. Fails soft (a Reference
    with the reason) unless ``strict`` (then the measurement's error is raised)."""
    key = os.path.abspath(path)
    try:
        st = os.stat(key)
        ck = (key, st.st_size, st.st_mtime_ns)
    except OSError as err:
        if strict:
            raise ConfigError(f"cannot read {path}: {err.strerror or err}", source="--hemoglobin-reference") from None
        return none(f"no hemoglobin reference: cannot read {path} ({err.strerror or err})")
    hit = _CACHE.get(ck)
    if hit is not None and (hit.record is not None or not strict):
        return hit
    try:
        ref = Reference(check_record(_measure(path), path), None, "session", path)
    except LabrigError as err:
        if strict:
            raise
        ref = none(f"no hemoglobin reference from this session: {err}")
    except Exception as err:  # fail soft: the app opens without the third handle; the terminal gets the cause
        if strict:
            raise
        print(f"hemoglobin reference: the measurement failed: {type(err).__name__}: {err}", file=sys.stderr)
        ref = none(f"no hemoglobin reference: the measurement of this session failed ({type(err).__name__}: {err})")
    _CACHE[ck] = ref
    return ref


def from_file(path: str) -> Reference:
    """``--hemoglobin-reference FILE``: a basis JSON with the record, or a SESSION.h5 of the protocol (measured).
    A clear error naming the option otherwise."""
    from labrig.ui.app.saving import is_session

    opt = "--hemoglobin-reference"
    if not os.path.isfile(path):
        raise ConfigError(f"no such file {path}", source=opt)
    if is_session(path):
        try:
            ref = from_session(path, strict=True)
        except LabrigError as err:
            raise ConfigError(str(err), source=opt) from None
        return Reference(ref.record, None, "file", path)
    try:
        with open(path, encoding="utf-8") as fh:
            obj = json.load(fh)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read {path} as JSON: {err}; give the basis file `labrig hemoglobin-reference "
                          "SESSION.h5 -o basis.json` wrote, or the SESSION.h5", source=opt) from None
    try:
        return from_json(obj, path, "file")
    except InputError as err:
        raise ConfigError(str(err), source=opt) from None


def at_open(input_path: str, given: str | None) -> Reference:
    """The reference when the app opens: ``given`` (``--hemoglobin-reference``) if any, else the opened session's
    blanching (fails soft), else none with the reason."""
    from labrig.ui.app.saving import is_session

    if given is not None:
        return from_file(given)
    if not is_session(input_path):
        return none("no hemoglobin reference: the input is an image, not a session with blanching captures; open a "
                    "basis JSON that `labrig hemoglobin-reference SESSION.h5 -o FILE` wrote (open reference..., or "
                    "labrig app --hemoglobin-reference FILE)")
    return from_session(input_path)
