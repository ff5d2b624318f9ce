"""The checks a session applies to what it is given before anything is archived: names, subject codes and
sample attributes (privacy), attribute values, per-frame metadata, frames and analysis arrays.

Each raises :class:`labrig.errors.InputError` naming the argument; the normalisers return what the archive
stores (plain Python values, flat keys, arrays of one dtype per key).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from labrig.archive.records import META_DIGEST_ATTR
from labrig.errors import InputError

SESSION_STATUSES = ("running", "complete", "aborted")
STEP_STATUSES = ("pending", "running", "done", "skipped", "failed")
SAMPLE_KINDS = ("phantom", "subject", "reference")
COMPRESSIONS = ("gzip", "lzf", "scaleoffset", "none")

#: Sample attribute keys refused for every sample (compared case-insensitively, ignoring ``_``/``-``/spaces,
#: and also as a word inside a longer key such as ``subject_name``): these would identify a person.
FORBIDDEN_SAMPLE_KEYS = frozenset({
    "name", "firstname", "givenname", "surname", "lastname", "familyname", "fullname", "maidenname",
    "birth", "birthdate", "birthday", "dob", "dateofbirth", "placeofbirth", "address", "street", "postcode",
    "zipcode", "email", "mail", "phone", "telephone", "mobile", "ssn", "passport", "insurance", "initials",
})
_FORBIDDEN_WORDS = frozenset({"name", "birth", "birthdate", "birthday", "dob", "address", "email", "phone",
                              "telephone", "mobile", "surname", "initials"})

_SUBJECT_CODE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,15}$")
NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.:+@=-]{0,127}$")
KIND_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")
_DATE_RE = re.compile(r"(19|20)\d\d[-./]?(0[1-9]|1[0-2])[-./]?(0[1-9]|[12]\d|3[01])"
                      r"|\b(0?[1-9]|[12]\d|3[01])[-./](0?[1-9]|1[0-2])[-./](19|20)?\d\d\b")
_EMAIL_RE = re.compile(r"[^@\s]+@[^@\s]+\.[A-Za-z]{2,}")
# Per-frame keys that must be finite (NaN elsewhere means "not known / not applicable", e.g. the analyzer
# angle of a dark frame taken before the rotator was homed).
_FINITE_PER_FRAME = frozenset({"exposure_s", "gain", "timestamp", "black_level", "white_level"})
# ------------------------------------------------------------------------------------------------------
# validation


def check_name(value: Any, what: str, regex: re.Pattern[str] = NAME_RE) -> str:
    if not isinstance(value, str) or not regex.match(value):
        raise InputError(f"{value!r} is not usable as a {what}; use letters, digits and _ . : + @ = - "
                         f"(no '/', spaces or leading '.'), at most {128 if regex is NAME_RE else 32} characters",
                         name=what)
    return value


def check_subject_code(code: str) -> str:
    """Validate a subject's pseudonymous code and return it.

    The format is 1 to 16 characters, letters, digits, ``_`` and ``-``, starting with a letter or digit
    (e.g. ``S017``, ``pilot-03``). Codes that look like a date (``19850302``, ``1985-03-02``) or an email
    address are refused. Whether a code is somebody's name cannot be checked: issue codes from a list kept
    outside the archive (the key between code and person must never be stored in a session).

    Raises
    ------
    InputError
        if the code does not have that format.
    """
    if not isinstance(code, str) or not _SUBJECT_CODE_RE.match(code):
        raise InputError(f"subject code {code!r} must be 1-16 letters, digits, '_' or '-' starting with a letter "
                         "or digit (a pseudonymous code such as 'S017', never a name)", name="sample_id")
    if _DATE_RE.search(code):
        raise InputError(f"subject code {code!r} looks like a date; use a pseudonymous code such as 'S017', "
                         "never a birth date", name="sample_id")
    return code


def _forbidden_key(key: str) -> bool:
    norm = re.sub(r"[\s_\-.]", "", key).lower()
    if norm in FORBIDDEN_SAMPLE_KEYS:
        return True
    words = re.split(r"[\s_\-.]+|(?<=[a-z])(?=[A-Z])", key)
    return any(w.lower() in _FORBIDDEN_WORDS for w in words if w)


def _norm_scalar(v: Any, where: str) -> Any:
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        iv = int(v)
        if not -(2**63) <= iv < 2**63:
            raise InputError(f"integer {iv} does not fit 64 bits; store it as a string", name=where)
        return iv
    if isinstance(v, float | np.floating):
        fv = float(v)
        if not math.isfinite(fv):
            raise InputError(f"value is {fv}; archive only finite numbers (drop the entry or store a flag)",
                             name=where)
        return fv
    if isinstance(v, str):
        if "\x00" in v:
            raise InputError("string contains a NUL character; remove it", name=where)
        return v
    raise InputError(f"value {v!r} of type {type(v).__name__} cannot be archived; use a number, bool, string "
                     "or a flat list of one of those (JSON-encode anything nested)", name=where)


def _norm_value(v: Any, where: str) -> Any:
    if isinstance(v, list | tuple | np.ndarray):
        items = np.asarray(v).ravel().tolist() if isinstance(v, np.ndarray) else list(v)
        if isinstance(v, np.ndarray) and v.ndim > 1:
            raise InputError(f"array of shape {v.shape} as an attribute; store arrays with write_analysis, "
                             "or pass a flat list", name=where)
        out = [_norm_scalar(x, where) for x in items]
        kinds = {("b" if isinstance(x, bool) else "n" if isinstance(x, int | float) else "s") for x in out}
        if len(kinds) > 1:
            raise InputError("a list attribute mixes numbers, bools and strings; use one type", name=where)
        if kinds == {"n"} and any(isinstance(x, float) for x in out):
            out = [float(x) for x in out]
        return out
    return _norm_scalar(v, where)


def norm_attrs(attrs: Mapping[str, Any] | None, what: str, reserved: frozenset[str] = frozenset()
                ) -> dict[str, Any]:
    if attrs is None:
        return {}
    if not isinstance(attrs, Mapping):
        raise InputError(f"must be a dict of attribute name to value, not {type(attrs).__name__}", name=what)
    out: dict[str, Any] = {}
    for k, v in attrs.items():
        if not isinstance(k, str) or not k or "/" in k or k.startswith(".") or "__" in k:
            raise InputError(f"attribute name {k!r} is not usable; use a non-empty string without '/' or '__'",
                             name=what)
        if k in reserved:
            raise InputError(f"attribute {k!r} is set by the archive itself; rename yours", name=what)
        if v is None:
            continue  # "not known": not stored
        if isinstance(v, Mapping):
            for sk, sv in norm_attrs(v, f"{what}[{k!r}]").items():
                out[f"{k}.{sk}"] = sv
            continue
        out[k] = _norm_value(v, f"{what}[{k!r}]")
    return out


def norm_per_frame(per_frame: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
    if not isinstance(per_frame, Mapping):
        raise InputError("must be a dict of key to a sequence of one value per frame", name="per_frame")
    out: dict[str, np.ndarray] = {}
    for key, values in per_frame.items():
        check_name(key, "per_frame key")
        where = f"per_frame[{key!r}]"
        try:
            a = np.asarray(values)
        except ValueError as err:
            raise InputError(f"cannot be read as one value per frame ({err})", name=where) from None
        if a.ndim != 1 or a.shape[0] != n:
            raise InputError(f"has shape {a.shape}; give exactly one value per frame ({n})", name=where)
        if a.dtype.kind == "b":
            a = a.astype(bool)
        elif a.dtype.kind in "iu":
            if a.dtype.kind == "u" and a.dtype.itemsize == 8 and n and int(a.max()) >= 2**63:
                raise InputError("unsigned values do not fit 64-bit signed integers", name=where)
            a = a.astype(np.int64)
        elif a.dtype.kind == "f":
            a = a.astype(np.float64)
            if np.isinf(a).any():
                raise InputError("contains infinite values; archive finite numbers (NaN may mark 'unknown')",
                                 name=where)
            if key in _FINITE_PER_FRAME and np.isnan(a).any():
                raise InputError(f"contains NaN; {key} must be known for every frame", name=where)
        elif a.dtype.kind == "U":
            a = a.astype(str)
        else:
            raise InputError(f"values of dtype {a.dtype} (e.g. None or mixed types) cannot be archived; use "
                             "numbers, bools or strings, one type per key (e.g. laser_line='' when off)",
                             name=where)
        out[key] = a
    return out


def check_frames(frames: Any) -> np.ndarray:
    if not isinstance(frames, np.ndarray):
        raise InputError(f"must be a numpy array, not {type(frames).__name__}", name="frames")
    if frames.dtype.kind != "u" or frames.dtype.itemsize != 2:
        raise InputError(f"has dtype {frames.dtype}; archive raw frames as uint16 (convert with "
                         "np.asarray(frames, dtype=np.uint16) only if they are raw counts)", name="frames")
    if frames.ndim not in (3, 4) or (frames.ndim == 4 and frames.shape[3] != 3):
        raise InputError(f"has shape {frames.shape}; use (n, H, W) or (n, H, W, 3) in RGB order", name="frames")
    if min(frames.shape) == 0:
        raise InputError(f"has shape {frames.shape}; a capture needs at least one non-empty frame",
                         name="frames")
    return frames


def check_arrays(arrays: Mapping[str, Any], allow_nonfinite: bool) -> dict[str, np.ndarray]:
    if not isinstance(arrays, Mapping):
        raise InputError("must be a dict of name to numpy array", name="arrays")
    out: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        check_name(k, "array name")
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise InputError(f"has dtype {a.dtype}; analysis arrays are bool, integer or float", name=f"arrays[{k!r}]")
        if a.dtype.kind == "f" and not allow_nonfinite and not np.isfinite(a).all():
            raise InputError("contains NaN or Inf; mask them or pass allow_nonfinite=True to store them "
                             "on purpose", name=f"arrays[{k!r}]")
        out[k] = np.array(a, copy=True)
    return out


def json_roundtrip(rec: dict[str, Any]) -> dict[str, Any]:
    """A journal record as it reads back from JSON (what both stores then hold)."""
    return json.loads(json.dumps(rec, allow_nan=False))


def check_sample(sample_id: str, kind: str, attrs: Mapping[str, Any]) -> dict[str, Any]:
    """A sample's attributes, normalised, once its id, kind and attributes hold no personal data (see
    :meth:`labrig.session.Session.add_sample`); InputError naming what is refused otherwise."""
    if kind not in SAMPLE_KINDS:
        raise InputError(f"{kind!r}; use one of {list(SAMPLE_KINDS)}", name="kind")
    if kind == "subject":
        check_subject_code(sample_id)
    else:
        check_name(sample_id, "sample_id")
    for key in attrs:
        if _forbidden_key(key):
            raise InputError(f"attribute {key!r} would identify a person; the archive holds no names, birth "
                             "dates or contact details. Describe phantoms with e.g. 'label' and keep "
                             "subjects' identities outside the archive", name="add_sample")
    norm = norm_attrs(attrs, "sample attrs", reserved=frozenset({"kind", "NX_class", META_DIGEST_ATTR}))
    if kind == "subject":
        for key, v in norm.items():
            for s in (v if isinstance(v, list) else [v]):
                if isinstance(s, str) and (_DATE_RE.search(s) or _EMAIL_RE.search(s)):
                    raise InputError(f"value {s!r} looks like a date or an email address; subjects carry "
                                     "no personal data (a visit date belongs to the session, which has "
                                     "its own time)", name=f"sample attrs[{key!r}]")
    return norm
