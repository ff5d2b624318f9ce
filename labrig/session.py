"""The session archive: one contract, two stores (HDF5 on disk, and in memory for tests).

A session holds everything a capture run produced and everything needed to redo its analysis: provenance,
the rig configuration, device identities, samples, the protocol's steps and their state, raw frames with
their per-frame metadata, calibrations, and derived analyses.

Public API
----------
- :func:`create_session` (HDF5 file), :class:`MemorySession` (same constructor minus ``path``),
  :func:`open_session` (``mode="r"`` read-only, ``mode="a"`` to resume).
- :class:`Session` methods (both stores): ``add_instrument``, ``add_sample``, ``begin_step``,
  ``finish_step``, ``add_capture``, ``captures``, ``set_calibration``, ``calibration``, ``write_analysis``,
  ``analysis``, ``find_analysis``, ``set_status``, ``verify``, ``close``; properties ``steps``,
  ``current_step``, ``status``, ``provenance``, ``rig_toml``, ``protocol_text``, ``sim_config``.
- Records: :class:`StepRecord`, :class:`Capture`, :class:`Problem`.

Crash safety (HDF5 store)
-------------------------
A running session never modifies a file that already holds committed data. ``SESSION.h5`` is written once,
atomically (temporary file, then ``rename``), with the layout and header at creation. Everything after that
goes to a side folder ``SESSION.h5.wal/``: each capture (and each analysis) into its own small HDF5 file,
written under a temporary name and renamed when complete, and a journal of JSON lines, each with a CRC, that
commits every change (capture completed, step begun or finished, sample, calibration, status). A record is
committed once its line is in the journal; a line torn by a kill is detected by its CRC and dropped.
Opening the session replays the journal over ``SESSION.h5``. ``close()`` consolidates: a copy of
``SESSION.h5`` receives the new captures and header and replaces the original by ``rename``; the side folder
is then removed (a copy that was absorbed but not yet removed is recognised by its journal id). So at every
instant the committed state on disk is readable, whatever moment the process is killed at, and a session
that was killed is resumed with ``open_session(path, "a")``. This was chosen over plain flushed HDF5 (a kill
between flushes can leave the metadata cache half written, and HDF5 reuses freed space in place) and over
SWMR (no new datasets can be created in SWMR mode); ``tests/session/test_sigkill.py`` checks it.

Frames and checksums
--------------------
Frames are stored one per chunk. By default a capture is committed uncompressed (``live_compression="none"``,
so that ``add_capture`` keeps up with the disk) and compressed losslessly (gzip level 1 with shuffle, in
threads, deflate by ISA-L) when ``close()`` consolidates. Every frame's XXH3-128 digest is computed in
parallel with the write, and the capture's ``checksum`` is the XXH3-128 of those digests
(:func:`frames_checksum`), so that ``verify`` names the damaged frame. Why XXH3-128 and not SHA-256 (what
the first design started from): the checksums sit in the file they guard, so they detect damage (bit rot, a torn
copy, a bad disk), never tampering, which would rewrite them too; for damage a 128-bit non-cryptographic
hash is as sure (a 2^-128 chance of missing it) and it runs at 24 GB/s on one core here against SHA-256's
1.1 GB/s (BLAKE3: 6 GB/s), so hashing no longer costs more than writing the frames and ``add_capture``
keeps pace with ``ndarray.tofile`` even when the second core is busy. ``xxh128sum`` gives a frame's digest
from its raw bytes. Texts (protocol, rig) keep SHA-256. ``bench/archive_throughput.py`` measures it.

Example
-------
>>> s = MemorySession(protocol="pair", protocol_text="", operator="me", rig_toml="", steps=["dark"])
>>> s.begin_step("dark")
>>> s.add_capture("dark", np.zeros((2, 4, 4), np.uint16), {"exposure_s": [0.1, 0.1]}, sample=None,
...               step="dark")
'0001_dark'
>>> s.finish_step("dark"); s.next_step is None
True

Privacy
-------
Subjects are stored by pseudonymous code only; see :func:`check_subject_code` and
:data:`FORBIDDEN_SAMPLE_KEYS`.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import platform
import re
import socket
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labrig import __version__
from labrig._records import (  # re-exported: the records and checksums live in labrig._records
    ANALYSIS_SYSTEM_ATTRS,
    CAPTURE_SYSTEM_ATTRS,
    FORMAT_VERSION,
    META_DIGEST_ATTR,
    Problem,
    StepRecord,
    Store,
    _AnalysisMeta,
    _CaptureMeta,
    _now,
    _State,
    array_checksum,
    combine_digests,
    frame_digests,
    frames_checksum,
)
from labrig.errors import ArchiveError, InputError

__all__ = [
    "FORMAT_VERSION", "SESSION_STATUSES", "STEP_STATUSES", "SAMPLE_KINDS", "FORBIDDEN_SAMPLE_KEYS",
    "COMPRESSIONS", "StepRecord", "Capture", "Problem", "Session", "MemorySession", "create_session",
    "open_session", "salvage_session", "check_subject_code", "frames_checksum", "array_checksum", "frame_digests", "combine_digests",
]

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
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.:+@=-]{0,127}$")
_KIND_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")
_DATE_RE = re.compile(r"(19|20)\d\d[-./]?(0[1-9]|1[0-2])[-./]?(0[1-9]|[12]\d|3[01])"
                      r"|\b(0?[1-9]|[12]\d|3[01])[-./](0?[1-9]|1[0-2])[-./](19|20)?\d\d\b")
_EMAIL_RE = re.compile(r"[^@\s]+@[^@\s]+\.[A-Za-z]{2,}")
# Per-frame keys that must be finite (NaN elsewhere means "not known / not applicable", e.g. the analyzer
# angle of a dark frame taken before the rotator was homed).
_FINITE_PER_FRAME = frozenset({"exposure_s", "gain", "timestamp", "black_level", "white_level"})
# ------------------------------------------------------------------------------------------------------
# validation


def _check_name(value: Any, what: str, regex: re.Pattern[str] = _NAME_RE) -> str:
    if not isinstance(value, str) or not regex.match(value):
        raise InputError(f"{value!r} is not usable as a {what}; use letters, digits and _ . : + @ = - "
                         f"(no '/', spaces or leading '.'), at most {128 if regex is _NAME_RE else 32} characters",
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


def _norm_attrs(attrs: Mapping[str, Any] | None, what: str, reserved: frozenset[str] = frozenset()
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
            for sk, sv in _norm_attrs(v, f"{what}[{k!r}]").items():
                out[f"{k}.{sk}"] = sv
            continue
        out[k] = _norm_value(v, f"{what}[{k!r}]")
    return out


def _norm_per_frame(per_frame: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
    if not isinstance(per_frame, Mapping):
        raise InputError("must be a dict of key to a sequence of one value per frame", name="per_frame")
    out: dict[str, np.ndarray] = {}
    for key, values in per_frame.items():
        _check_name(key, "per_frame key")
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


def _check_frames(frames: Any) -> np.ndarray:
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


def _check_arrays(arrays: Mapping[str, Any], allow_nonfinite: bool) -> dict[str, np.ndarray]:
    if not isinstance(arrays, Mapping):
        raise InputError("must be a dict of name to numpy array", name="arrays")
    out: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        _check_name(k, "array name")
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise InputError(f"has dtype {a.dtype}; analysis arrays are bool, integer or float", name=f"arrays[{k!r}]")
        if a.dtype.kind == "f" and not allow_nonfinite and not np.isfinite(a).all():
            raise InputError("contains NaN or Inf; mask them or pass allow_nonfinite=True to store them "
                             "on purpose", name=f"arrays[{k!r}]")
        out[k] = np.array(a, copy=True)
    return out


def _json_roundtrip(rec: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(rec, allow_nan=False))


# ------------------------------------------------------------------------------------------------------
# public records backed by a store


class Capture:
    """One capture: raw frames and their per-frame metadata.

    Attributes
    ----------
    name : "<seq:04d>_<kind>", unique in the session.
    kind, sample, step : what was captured, of which sample (None if none), in which step.
    attrs : the capture's own attributes (exposure plan, bayer pattern, pixel_mm, ...), a copy.
    checksum : checksum of the frame bytes: XXH3-128 over the per-frame XXH3-128 digests (:func:`frames_checksum`);
        None for a capture of a session with ``checksum="close"`` that was not consolidated yet.
    n_frames : number of frames n.
    frame_shape : (H, W) or (H, W, 3).
    superseded : True for captures of a step attempt that was interrupted and redone.
    """

    def __init__(self, session: Session, meta: _CaptureMeta) -> None:
        self._session = session
        self._meta = meta
        self._per_frame: dict[str, np.ndarray] | None = None

    name = property(lambda self: self._meta.name)
    kind = property(lambda self: self._meta.kind)
    sample = property(lambda self: self._meta.sample)
    step = property(lambda self: self._meta.step)
    seq = property(lambda self: self._meta.seq)
    checksum = property(lambda self: self._meta.checksum)
    n_frames = property(lambda self: self._meta.n_frames)
    created = property(lambda self: self._meta.created)
    superseded = property(lambda self: self._meta.superseded)
    attempt = property(lambda self: self._meta.attempt)

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self._meta.frame_shape)

    @property
    def attrs(self) -> dict[str, Any]:
        return copy.deepcopy(self._meta.attrs)

    @property
    def frames(self) -> np.ndarray:
        """All frames, uint16, shape (n, H, W) or (n, H, W, 3); read from the store on each access."""
        return self._session._store_for_read().read_frames(self._meta, None)

    def frame(self, index: int) -> np.ndarray:
        """One frame, uint16, shape (H, W) or (H, W, 3)."""
        if not -self.n_frames <= index < self.n_frames:
            raise InputError(f"frame {index} does not exist; capture {self.name} has {self.n_frames}",
                             name="index")
        return self._session._store_for_read().read_frames(self._meta, index % self.n_frames)

    @property
    def per_frame(self) -> dict[str, np.ndarray]:
        """Per-frame metadata: key -> array of length n (float64, int64, bool or str). Read once per session
        (committed captures do not change), returned as copies."""
        if self._per_frame is None:
            store = self._session._store_for_read()
            cache = self._session._per_frame_cache
            if self._meta.name not in cache:
                cache[self._meta.name] = store.read_per_frame(self._meta)
            self._per_frame = cache[self._meta.name]
        return {k: v.copy() for k, v in self._per_frame.items()}

    def __repr__(self) -> str:
        return (f"Capture({self.name!r}, kind={self.kind!r}, sample={self.sample!r}, step={self.step!r}, "
                f"n_frames={self.n_frames}, frame_shape={self.frame_shape})")


class Session:
    """A session archive. Create with :func:`create_session` or :class:`MemorySession`, open with
    :func:`open_session`. Use as a context manager; :meth:`close` makes the HDF5 file whole.

    Not thread-safe: one writer thread per session.
    """

    def __init__(self, store: Store, state: _State, *, writable: bool) -> None:
        self._store = store
        self._state = state
        self._writable = writable
        self._closed = False
        self._per_frame_cache: dict[str, dict[str, np.ndarray]] = {}

    # -- basics -------------------------------------------------------------------------------------
    @property
    def path(self) -> Path | None:
        """The HDF5 file (None for a memory session)."""
        return self._store.path

    @property
    def mode(self) -> str:
        return "a" if self._writable else "r"

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def interrupted(self) -> bool:
        """True when the session was found as left by a process that did not close it (killed, crashed)."""
        return bool(self._store.interrupted)

    @property
    def recovery_notes(self) -> list[str]:
        """What opening found and set aside: torn journal lines, incomplete capture files."""
        return list(self._store.notes)

    def _store_for_read(self) -> Store:
        if self._closed:
            raise ArchiveError("the session is closed; open it again with open_session(path)",
                               path=self._path_str)
        return self._store

    @property
    def _path_str(self) -> str | None:
        return None if self.path is None else str(self.path)

    def _check_writable(self) -> None:
        self._store_for_read()
        if not self._writable:
            raise ArchiveError("the session is open read-only; open it with open_session(path, mode='a') to "
                               "change it", path=self._path_str)

    def _commit(self, rec: dict[str, Any]) -> None:
        rec = _json_roundtrip(rec)
        self._store.append(rec)
        self._state.apply(rec)

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the session. The HDF5 store consolidates the side folder into the file (see module notes)."""
        if self._closed:
            return
        self._closed = True
        self._store.close(self._state, consolidate=self._writable)

    def __repr__(self) -> str:
        where = self.path if self.path is not None else "memory"
        return (f"<Session {where} protocol={self.protocol!r} status={self.status!r} "
                f"captures={len(self._state.captures)}{' closed' if self._closed else ''}>")

    # -- header -------------------------------------------------------------------------------------
    def _h(self, key: str) -> Any:
        return self._state.header.get(key)

    protocol = property(lambda self: self._h("protocol"), doc="protocol name")
    protocol_text = property(lambda self: self._h("protocol_text"), doc="protocol file text (TOML)")
    operator = property(lambda self: self._h("operator"))
    rig_toml = property(lambda self: self._h("rig_toml"), doc="rig configuration (TOML text)")
    sim_config = property(lambda self: self._h("sim_config"), doc="simulated world configuration, or None")
    seed = property(lambda self: self._h("seed"))
    created = property(lambda self: self._h("created"), doc="UTC ISO 8601 creation time")
    format_version = property(lambda self: self._h("format_version"))

    @property
    def extra(self) -> dict[str, Any]:
        return copy.deepcopy(self._h("extra") or {})

    @property
    def provenance(self) -> dict[str, Any]:
        """labrig_version, created, operator, protocol, protocol_sha256, python, numpy, h5py, platform,
        hostname, seed, simulated."""
        return copy.deepcopy(self._h("provenance"))

    @property
    def status(self) -> str:
        return self._state.status

    @property
    def status_reason(self) -> str | None:
        return self._state.status_reason

    def set_status(self, status: str, reason: str | None = None) -> None:
        """Set the session status: "running", "complete" or "aborted" (aborted needs a ``reason``)."""
        self._check_writable()
        if status not in SESSION_STATUSES:
            raise InputError(f"{status!r}; use one of {list(SESSION_STATUSES)}", name="status")
        if status == "aborted" and reason is None:
            raise InputError("an aborted session needs a reason (what failed, for the record)", name="reason")
        if status == "complete" and self.current_step is not None:
            raise ArchiveError(f"step {self.current_step!r} is still running; finish it before marking the "
                               "session complete", path=self._path_str)
        if reason is not None and not isinstance(reason, str):
            raise InputError("must be a string or None", name="reason")
        self._commit({"op": "status", "status": status, "reason": reason, "time": _now()})

    # -- instruments and samples ---------------------------------------------------------------------
    def add_instrument(self, name: str, identity: Mapping[str, Any]) -> None:
        """Record a device's identity (driver, model, serial, firmware, port, ...). Re-adding a name
        replaces its identity (a device re-identified after a reconnect)."""
        self._check_writable()
        _check_name(name, "instrument name")
        ident = _norm_attrs(identity, "identity", reserved=frozenset({"NX_class", META_DIGEST_ATTR}))
        self._commit({"op": "instrument", "name": name, "identity": ident})

    def instruments(self) -> dict[str, dict[str, Any]]:
        """device name -> identity (a copy)."""
        return copy.deepcopy(self._state.instruments)

    def add_sample(self, sample_id: str, kind: str, **attrs: Any) -> None:
        """Record a sample: ``kind`` "phantom", "subject" or "reference", and its attributes.

        Subjects are recorded by pseudonymous code only (:func:`check_subject_code`). For every sample,
        attribute keys that would identify a person (:data:`FORBIDDEN_SAMPLE_KEYS`: name, surname, birth date,
        address, email, phone, ...) are refused; for subjects also string values that look like a date or an
        email address. Adding the same sample again with the same kind and attributes does nothing (so a
        resumed protocol may repeat it); different ones raise ArchiveError.
        """
        self._check_writable()
        if kind not in SAMPLE_KINDS:
            raise InputError(f"{kind!r}; use one of {list(SAMPLE_KINDS)}", name="kind")
        if kind == "subject":
            check_subject_code(sample_id)
        else:
            _check_name(sample_id, "sample_id")
        for key in attrs:
            if _forbidden_key(key):
                raise InputError(f"attribute {key!r} would identify a person; the archive holds no names, birth "
                                 "dates or contact details. Describe phantoms with e.g. 'label' and keep "
                                 "subjects' identities outside the archive", name="add_sample")
        norm = _norm_attrs(attrs, "sample attrs", reserved=frozenset({"kind", "NX_class", META_DIGEST_ATTR}))
        if kind == "subject":
            for key, v in norm.items():
                for s in (v if isinstance(v, list) else [v]):
                    if isinstance(s, str) and (_DATE_RE.search(s) or _EMAIL_RE.search(s)):
                        raise InputError(f"value {s!r} looks like a date or an email address; subjects carry "
                                         "no personal data (a visit date belongs to the session, which has "
                                         "its own time)", name=f"sample attrs[{key!r}]")
        old = self._state.samples.get(sample_id)
        new = {"kind": kind, **norm}
        if old is not None:
            if old == new:
                return
            raise ArchiveError(f"sample {sample_id!r} is already recorded as {old}; use another id",
                               path=self._path_str)
        self._commit({"op": "sample", "id": sample_id, "kind": kind, "attrs": norm})

    def samples(self) -> dict[str, dict[str, Any]]:
        """sample_id -> {"kind": ..., attrs...} (a copy)."""
        return copy.deepcopy(self._state.samples)

    # -- steps --------------------------------------------------------------------------------------
    @property
    def steps(self) -> list[StepRecord]:
        """The protocol's steps in order, with their state. The first with ``not finished_ok`` is where a
        resumed run continues."""
        return list(self._state.steps.values())

    def step(self, step_id: str) -> StepRecord:
        try:
            return self._state.steps[step_id]
        except KeyError:
            raise ArchiveError(f"no step {step_id!r}; the session's steps are {list(self._state.steps)}",
                               path=self._path_str) from None

    @property
    def current_step(self) -> str | None:
        """The step that is running (also after a kill: the one that was running), or None."""
        return next((s.id for s in self._state.steps.values() if s.status == "running"), None)

    @property
    def next_step(self) -> str | None:
        """The first step that is not done or skipped, or None when all are."""
        return next((s.id for s in self._state.steps.values() if not s.finished_ok), None)

    def begin_step(self, step_id: str, *, keep_partial: bool = False) -> None:
        """Mark a step running. A step that was running (interrupted) or failed may be begun again; the
        captures of the unfinished attempt are then marked superseded (kept in the file, hidden from
        :meth:`captures`) unless ``keep_partial``."""
        self._check_writable()
        rec = self.step(step_id)
        cur = self.current_step
        if cur is not None and cur != step_id:
            raise ArchiveError(f"step {cur!r} is still running; finish it before beginning {step_id!r}",
                               path=self._path_str)
        if rec.status in ("done", "skipped"):
            raise ArchiveError(f"step {step_id!r} is already {rec.status}; resume at session.next_step "
                               f"({self.next_step!r})", path=self._path_str)
        if not keep_partial:
            stale = [c.name for c in self._state.captures.values()
                     if c.step == step_id and not c.superseded]
            if stale:
                self._commit({"op": "supersede", "names": stale, "step": step_id, "time": _now()})
        self._commit({"op": "step", "id": step_id, "status": "running", "reason": None, "started": _now(),
                      "finished": None, "attempts": rec.attempts + 1})

    def finish_step(self, step_id: str, status: str = "done", reason: str | None = None) -> None:
        """End a step: "done", "failed" (needs a reason) or "skipped" (needs a reason; a pending step may
        be skipped without being begun)."""
        self._check_writable()
        rec = self.step(step_id)
        if status not in ("done", "skipped", "failed"):
            raise InputError(f"{status!r}; a step finishes as 'done', 'skipped' or 'failed'", name="status")
        if status in ("skipped", "failed") and reason is None:
            raise InputError(f"a {status} step needs a reason (the archive records the gap)", name="reason")
        if rec.status != "running" and not (status == "skipped" and rec.status == "pending"):
            raise ArchiveError(f"step {step_id!r} is {rec.status}, not running; begin_step({step_id!r}) first",
                               path=self._path_str)
        self._commit({"op": "step", "id": step_id, "status": status, "reason": reason, "started": rec.started,
                      "finished": _now(), "attempts": rec.attempts})

    # -- captures -----------------------------------------------------------------------------------
    def add_capture(self, kind: str, frames: np.ndarray, per_frame: Mapping[str, Sequence[Any]], *,
                    sample: str | None, step: str, attrs: Mapping[str, Any] | None = None) -> str:
        """Archive one capture and return its name ("<seq:04d>_<kind>").

        Parameters
        ----------
        kind : what it is ("dark", "white", "pp", "ps", "psf", ...): letters, digits, ``_``, ``-``.
        frames : uint16 array, shape (n, H, W) or (n, H, W, 3) (RGB), raw counts.
        per_frame : key -> sequence of n values (exposure_s [s], gain, polarizer_deg [deg], laser_line,
            laser_mw [mW], laser_on, timestamp [s], black_level, white_level, ...). Numbers, bools or strings,
            one type per key; NaN may mark "unknown" except for exposure_s, gain, timestamp, black_level,
            white_level; Inf is refused.
        sample : a sample added with :meth:`add_sample`, or None.
        step : the running step (see :meth:`begin_step`).
        attrs : the capture's own attributes (numbers, bools, strings, flat lists).

        Returns
        -------
        str
            The capture name. When this returns the capture is committed: it survives a kill.
        """
        self._check_writable()
        kind = _check_name(kind, "capture kind", _KIND_RE)
        frames = _check_frames(frames)
        n = frames.shape[0]
        pf = _norm_per_frame(per_frame, n)
        rec_step = self.step(step)
        if rec_step.status != "running":
            raise ArchiveError(f"step {step!r} is {rec_step.status}; captures belong to the running step "
                               f"(begin_step({step!r}) first)", path=self._path_str)
        if sample is not None and sample not in self._state.samples:
            raise ArchiveError(f"no sample {sample!r}; add_sample it first (samples: "
                               f"{list(self._state.samples)})", path=self._path_str)
        uattrs = _norm_attrs(attrs, "attrs", reserved=CAPTURE_SYSTEM_ATTRS)
        seq = self._state.next_seq
        name = f"{seq:04d}_{kind}"
        meta = _CaptureMeta(name=name, seq=seq, kind=kind, sample=sample, step=step, attrs=uattrs, checksum="",
                            n_frames=n, frame_shape=list(frames.shape[1:]),
                            per_frame_checksum={k: array_checksum(v) for k, v in pf.items()}, created=_now(),
                            attempt=rec_step.attempts)
        context = []
        if sample is not None:
            sattrs = self._state.samples[sample]
            context.append({"op": "sample", "id": sample, "kind": sattrs["kind"],
                            "attrs": {k: v for k, v in sattrs.items() if k != "kind"}})
        meta.checksum, meta.part = self._store.write_capture(meta, frames, pf, context)
        self._commit({"op": "capture", **meta.__dict__})
        return name

    def captures(self, kind: str | None = None, sample: str | None = None, step: str | None = None, *,
                 superseded: bool = False) -> list[Capture]:
        """Captures in the order taken, filtered by kind, sample and step; ``superseded=True`` also lists
        those of interrupted step attempts."""
        self._store_for_read()
        out = []
        for m in sorted(self._state.captures.values(), key=lambda c: c.seq):
            if (kind is None or m.kind == kind) and (sample is None or m.sample == sample) and \
                    (step is None or m.step == step) and (superseded or not m.superseded):
                out.append(Capture(self, m))
        return out

    def capture(self, name: str) -> Capture:
        try:
            return Capture(self, self._state.captures[name])
        except KeyError:
            raise ArchiveError(f"no capture {name!r}", path=self._path_str) from None

    # -- calibrations ---------------------------------------------------------------------------------
    def set_calibration(self, name: str, values: Mapping[str, Any]) -> None:
        """Store (or replace) a calibration, e.g. "polarizer": parallel_deg, crossed_deg and their sigmas.

        ``name`` may have '/'-separated parts ("sim_state/pair"); ``values`` are numbers, bools, strings or
        flat lists (None values are dropped, nested dicts flattened to "key.subkey")."""
        self._check_writable()
        if not isinstance(name, str) or not name:
            raise InputError("must be a non-empty string like 'polarizer'", name="name")
        for seg in name.split("/"):
            _check_name(seg, "calibration name")
        vals = _norm_attrs(values, "values", reserved=frozenset({"NX_class", META_DIGEST_ATTR}))
        self._commit({"op": "calibration", "name": name, "values": vals, "time": _now()})

    def calibration(self, name: str) -> dict[str, Any] | None:
        """The calibration's values, or None if the session has none of that name."""
        v = self._state.calibrations.get(name)
        return None if v is None else copy.deepcopy(v)

    def calibrations(self) -> list[str]:
        """Names of the calibrations stored."""
        return list(self._state.calibrations)

    # -- analyses -----------------------------------------------------------------------------------
    def write_analysis(self, path: str, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Any] | None = None,
                       *, sources: Sequence[str], fingerprint: str, allow_nonfinite: bool = False) -> None:
        """Store a derived result under /analysis/<path> (replacing one of that path).

        Parameters
        ----------
        path : "a/b/c", segments as names (letters, digits, ``_ . : + @ = -``).
        arrays : name -> bool/int/float array (any shape); NaN/Inf refused unless ``allow_nonfinite``.
        attrs : parameters and scalar results (numbers, bools, strings, flat lists).
        sources : the capture names (or analysis paths) it was computed from; they must exist.
        fingerprint : a digest of the inputs and parameters, so a re-run can find it (:meth:`find_analysis`).
        """
        self._check_writable()
        if not isinstance(path, str) or not path:
            raise InputError("must be a non-empty string like 'psf/P050/dipole'", name="path")
        for seg in path.split("/"):
            _check_name(seg, "analysis path segment")
        if not isinstance(fingerprint, str) or not fingerprint:
            raise InputError("must be a non-empty string (a digest of the inputs and parameters)",
                             name="fingerprint")
        if isinstance(sources, str):
            raise InputError("must be a list of capture names, not one string", name="sources")
        srcs = [str(s) for s in sources]
        for s in srcs:
            if s not in self._state.captures and s not in self._state.analyses:
                raise ArchiveError(f"source {s!r} is neither a capture nor an analysis of this session",
                                   path=self._path_str)
        arr = _check_arrays(arrays, allow_nonfinite)
        for other, m in self._state.analyses.items():
            if path.startswith(other + "/") and path[len(other) + 1:].split("/")[0] in m.arrays_checksum:
                raise InputError(f"analysis {other!r} has an array named like a part of {path!r}; choose another "
                                 "path", name="path")
            if other.startswith(path + "/") and other[len(path) + 1:].split("/")[0] in arr:
                raise InputError(f"an array name clashes with analysis {other!r} below {path!r}; rename it",
                                 name="arrays")
        uattrs = _norm_attrs(attrs, "attrs", reserved=ANALYSIS_SYSTEM_ATTRS)
        meta = _AnalysisMeta(path=path, attrs=uattrs, sources=srcs, fingerprint=fingerprint,
                             arrays_checksum={k: array_checksum(v) for k, v in arr.items()}, created=_now())
        meta.part = self._store.write_analysis(meta, arr)
        self._commit({"op": "analysis", **meta.__dict__})

    def analysis(self, path: str) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        """(arrays, attrs) of /analysis/<path>, or None. ``attrs`` also holds "sources", "fingerprint" and
        "created"."""
        store = self._store_for_read()
        m = self._state.analyses.get(path)
        if m is None:
            return None
        attrs = copy.deepcopy(m.attrs) | {"sources": list(m.sources), "fingerprint": m.fingerprint,
                                          "created": m.created}
        return store.read_analysis(m), attrs

    def find_analysis(self, fingerprint: str) -> str | None:
        """The path of the most recent analysis with this fingerprint, or None."""
        hits = [m for m in self._state.analyses.values() if m.fingerprint == fingerprint]
        return max(hits, key=lambda m: m.created).path if hits else None

    def analyses(self) -> list[str]:
        """Paths of the analyses stored."""
        return list(self._state.analyses)

    # -- verification --------------------------------------------------------------------------------
    def verify(self) -> list[Problem]:
        """Check structure, frame counts against per-frame lengths and every checksum; [] when intact."""
        store = self._store_for_read()
        problems: list[Problem] = list(store.structure_problems())
        st = self._state
        if st.header.get("format_version") != FORMAT_VERSION:
            problems.append(Problem("/", f"format_version {st.header.get('format_version')!r}, expected "
                                         f"{FORMAT_VERSION}"))
        if st.status not in SESSION_STATUSES:
            problems.append(Problem("/session", f"status {st.status!r} is not one of {SESSION_STATUSES}"))
        running = [s.id for s in st.steps.values() if s.status == "running"]
        if len(running) > 1:
            problems.append(Problem("/session/steps", f"more than one step running: {running}"))
        for s in st.steps.values():
            if s.status not in STEP_STATUSES:
                problems.append(Problem(f"/session/steps/{s.id}", f"status {s.status!r} unknown"))
        for m in sorted(st.captures.values(), key=lambda c: c.seq):
            problems += self._verify_capture(store, m)
        for a in st.analyses.values():
            where = f"/analysis/{a.path}"
            for src in a.sources:
                if src not in st.captures and src not in st.analyses:
                    problems.append(Problem(where, f"source {src!r} is missing"))
            try:
                arrays = store.read_analysis(a)
            except Exception as err:  # damaged storage surfaces as h5py/OS errors of many kinds
                problems.append(Problem(where, f"cannot be read: {err}"))
                continue
            if set(arrays) != set(a.arrays_checksum):
                problems.append(Problem(where, f"arrays {sorted(arrays)} != recorded {sorted(a.arrays_checksum)}"))
            for k, v in arrays.items():
                if k in a.arrays_checksum and array_checksum(v) != a.arrays_checksum[k]:
                    problems.append(Problem(f"{where}/{k}", "checksum mismatch (xxh3)"))
        return problems

    def _verify_capture(self, store: Any, m: _CaptureMeta) -> list[Problem]:
        where = f"/session/captures/{m.name}"
        out: list[Problem] = []
        if m.step not in self._state.steps:
            out.append(Problem(where, f"step {m.step!r} is not one of the session's steps"))
        if m.sample is not None and m.sample not in self._state.samples:
            out.append(Problem(where, f"sample {m.sample!r} is not recorded in /session/samples"))
        try:
            frames = store.read_frames(m, None)
        except Exception as err:  # damaged storage surfaces as h5py/OS errors of many kinds
            return out + [Problem(f"{where}/frames", f"cannot be read: {err}")]
        if frames.dtype != np.uint16:
            out.append(Problem(f"{where}/frames", f"dtype {frames.dtype}, expected uint16"))
        if frames.shape != (m.n_frames, *m.frame_shape):
            out.append(Problem(f"{where}/frames", f"shape {frames.shape}, recorded "
                                                  f"{(m.n_frames, *m.frame_shape)}"))
        elif m.checksum is not None:  # None: committed with checksum="close", hashed at consolidation
            digests = frame_digests(frames)
            if combine_digests(digests) != m.checksum:
                stored = store.read_frame_digests(m)
                bad = [i for i, d in enumerate(digests) if stored is not None and i < len(stored)
                       and d.hex() != stored[i]]
                which = f" (frame(s) {bad})" if bad else ""
                out.append(Problem(f"{where}/frames", f"checksum mismatch (xxh3): the frames are damaged{which}"))
        try:
            pf = store.read_per_frame(m)
        except Exception as err:  # damaged storage surfaces as h5py/OS errors of many kinds
            return out + [Problem(f"{where}/per_frame", f"cannot be read: {err}")]
        if set(pf) != set(m.per_frame_checksum):
            out.append(Problem(f"{where}/per_frame", f"keys {sorted(pf)} != recorded "
                                                     f"{sorted(m.per_frame_checksum)}"))
        for k, v in pf.items():
            if v.shape != (frames.shape[0],):
                out.append(Problem(f"{where}/per_frame/{k}", f"{v.shape[0] if v.ndim else 0} values for "
                                                             f"{frames.shape[0]} frames"))
            if k in m.per_frame_checksum and array_checksum(v) != m.per_frame_checksum[k]:
                out.append(Problem(f"{where}/per_frame/{k}", "checksum mismatch (xxh3)"))
        return out


# ------------------------------------------------------------------------------------------------------
# construction


def _header(*, protocol: str, protocol_text: str, operator: str, rig_toml: str, steps: Sequence[str],
            sim_config: str | None, seed: int | None, extra: Mapping[str, Any] | None) -> dict[str, Any]:
    for value, what in ((protocol, "protocol"), (protocol_text, "protocol_text"), (operator, "operator"),
                        (rig_toml, "rig_toml")):
        if not isinstance(value, str):
            raise InputError(f"must be a string, not {type(value).__name__}", name=what)
    if not protocol or not operator:
        raise InputError("protocol and operator must be non-empty (who ran what)", name="protocol/operator")
    if sim_config is not None and not isinstance(sim_config, str):
        raise InputError("must be the world configuration as text (TOML/JSON) or None", name="sim_config")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise InputError("must be an integer or None", name="seed")
    if isinstance(steps, str) or not isinstance(steps, Sequence):
        raise InputError("must be a list of step ids", name="steps")
    ids = [_check_name(s, "step id") for s in steps]
    if len(set(ids)) != len(ids):
        dup = sorted({s for s in ids if ids.count(s) > 1})
        raise InputError(f"step ids must be unique; repeated: {dup}", name="steps")
    try:
        extra_n = json.loads(json.dumps(dict(extra or {}), allow_nan=False))
    except (TypeError, ValueError) as err:
        raise InputError(f"must be JSON-serialisable with finite numbers ({err})", name="extra") from None
    created = _now()
    import h5py  # only for the version number in the provenance

    prov = {
        "labrig_version": __version__, "created": created, "operator": operator, "protocol": protocol,
        "protocol_sha256": hashlib.sha256(protocol_text.encode()).hexdigest(),
        "rig_sha256": hashlib.sha256(rig_toml.encode()).hexdigest(),
        "python": sys.version.split()[0], "numpy": np.__version__, "h5py": h5py.__version__,
        "hdf5": h5py.version.hdf5_version, "platform": platform.platform(), "hostname": socket.gethostname(),
        "seed": None if seed is None else int(seed), "simulated": sim_config is not None,
    }
    return {"format_version": FORMAT_VERSION, "labrig_version": __version__, "created": created,
            "protocol": protocol, "protocol_text": protocol_text, "operator": operator, "rig_toml": rig_toml,
            "sim_config": sim_config, "seed": None if seed is None else int(seed), "extra": extra_n,
            "provenance": prov, "steps": ids}


def _initial_state(header: dict[str, Any]) -> _State:
    st = _State(header={k: v for k, v in header.items() if k != "steps"})
    st.steps = {s: StepRecord(s) for s in header["steps"]}
    return st


class MemorySession(Session):
    """A session held in memory, with the same behaviour as the HDF5 one (for tests and dry runs).

    Parameters are those of :func:`create_session` without ``path`` and the storage options.
    """

    def __init__(self, *, protocol: str, protocol_text: str, operator: str, rig_toml: str, steps: list[str],
                 sim_config: str | None = None, seed: int | None = None, extra: dict | None = None) -> None:
        from labrig._store_memory import MemoryStore

        header = _header(protocol=protocol, protocol_text=protocol_text, operator=operator, rig_toml=rig_toml,
                         steps=steps, sim_config=sim_config, seed=seed, extra=extra)
        super().__init__(MemoryStore(), _initial_state(header), writable=True)


def _check_options(compression: str, live_compression: str, checksum: str) -> None:
    for value, what in ((compression, "compression"), (live_compression, "live_compression")):
        if value not in COMPRESSIONS:
            raise InputError(f"{value!r}; use one of {list(COMPRESSIONS)}", name=what)
    if checksum not in ("capture", "close"):
        raise InputError(f"{checksum!r}; use 'capture' (hash as each capture is written) or 'close' (hash "
                         "while consolidating)", name="checksum")


def create_session(path: str | Path, *, protocol: str, protocol_text: str, operator: str, rig_toml: str,
                   steps: list[str], sim_config: str | None = None, seed: int | None = None,
                   extra: dict | None = None, compression: str = "gzip", live_compression: str = "none",
                   durable: bool = True, workers: int | None = None, checksum: str = "capture") -> Session:
    """Create a session archive (HDF5) at ``path`` and return it open for writing.

    Parameters
    ----------
    path : the new file; it must not exist (resume an existing one with ``open_session(path, "a")``).
    protocol, protocol_text : protocol name and its file's text (hashed into the provenance).
    operator : who runs the session.
    rig_toml : the rig configuration (TOML text).
    steps : the protocol's step ids, in order; all start "pending".
    sim_config, seed : for simulated runs, the world configuration (text) and the seed.
    extra : further JSON-serialisable provenance.
    compression : compression of the frames in the consolidated SESSION.h5, all lossless: "gzip" (level 1
        with shuffle, compressed by ``workers`` threads; readable by every HDF5 tool), "lzf" (h5py's filter),
        "scaleoffset" (HDF5's integer bit packing) or "none".
    live_compression : compression of each capture as it is committed (same choices; default "none", so
        that ``add_capture`` keeps up with the disk). When it differs from ``compression`` the frames are
        compressed at ``close()``, while the side folder is consolidated (checked against their checksums).
        bench/archive_throughput.py measures both paths.
    durable : fsync each capture and journal record, so that a committed capture survives a power cut too
        (a SIGKILL is survived either way).
    workers : threads that hash and compress frames (default: up to 8, one per CPU).
    checksum : "capture" (default): every frame's XXH3-128 digest is computed while the capture is written, so
        each committed capture carries its checksum. "close": captures are committed without it (``Capture.checksum``
        is None, verify skips them) and hashed while ``close()`` consolidates, which takes the hashing, the
        larger part of add_capture's CPU time, off the capture path.
    """
    from labrig._store_hdf5 import Hdf5Store

    _check_options(compression, live_compression, checksum)
    header = _header(protocol=protocol, protocol_text=protocol_text, operator=operator, rig_toml=rig_toml,
                     steps=steps, sim_config=sim_config, seed=seed, extra=extra)
    state = _initial_state(header)
    store = Hdf5Store.create(Path(path), state, compression=compression, live_compression=live_compression,
                             durable=durable, workers=workers, checksum=checksum)
    return Session(store, state, writable=True)


def open_session(path: str | Path, mode: str = "r", *, compression: str = "gzip", live_compression: str = "none",
                 durable: bool = True, workers: int | None = None, checksum: str = "capture") -> Session:
    """Open a session archive: ``mode="r"`` read-only, ``mode="a"`` to continue it (resume).

    A session left by a killed process opens in either mode with everything committed before the kill;
    in mode "a" its incomplete leftovers are removed and :attr:`Session.interrupted` is True.
    ``compression``, ``live_compression``, ``durable``, ``workers`` and ``checksum`` (see
    :func:`create_session`) apply to captures added from now on (mode "a").
    """
    from labrig._store_hdf5 import Hdf5Store

    if mode not in ("r", "a"):
        raise InputError(f"{mode!r}; use 'r' (read) or 'a' (append/resume)", name="mode")
    _check_options(compression, live_compression, checksum)
    store, state = Hdf5Store.open(Path(path), writable=(mode == "a"), compression=compression,
                                  live_compression=live_compression, durable=durable, workers=workers,
                                  checksum=checksum)
    return Session(store, state, writable=(mode == "a"))


def salvage_session(path: str | Path, *, durable: bool = True, workers: int | None = None) -> Any:
    """Fold what is intact in a session's damaged side folder into its file; returns the plan it followed
    (:class:`labrig._salvage.SalvagePlan`: what was recovered, which steps' outcome is unknown, what could
    not be used, where the side folder was set aside).

    Used when the journal in ``SESSION.h5.wal/`` is damaged, cut or missing (``open_session(path, "a")``
    then refuses): every committed part carries its own record, so captures and analyses are recovered
    without it; steps whose end the journal no longer shows are marked failed (a resume takes them again),
    and the session is marked aborted with the reason. The consolidated copy is read back and checked
    before it replaces the file; the side folder is then renamed aside, not deleted. Raises ArchiveError
    when the journal is intact (nothing to salvage) or the copy does not check out (nothing changed).
    """
    from labrig._store_hdf5 import Hdf5Store

    store, state = Hdf5Store.open(Path(path), writable=True, compression="gzip", live_compression="none",
                                  durable=durable, workers=workers, salvage=True)
    plan = store.salvage_plan
    assert plan is not None  # open(salvage=True) refuses an intact journal
    store.close(state, consolidate=True)
    plan.kept = None if store.kept_wal is None else str(store.kept_wal)
    return plan
