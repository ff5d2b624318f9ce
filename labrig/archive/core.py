"""The session archive's contract: :class:`Session` and its :class:`Capture` records, over a store.

Both stores (HDF5 on disk, memory) sit behind the :class:`labrig.archive.records.Store` protocol; the session
validates every input (:mod:`labrig.archive.checks`), journals each change as a record and applies it to its
state. Create and open sessions with :mod:`labrig.session`, which re-exports these classes.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labrig.archive.checks import (
    KIND_RE,
    SESSION_STATUSES,
    STEP_STATUSES,
    check_arrays,
    check_frames,
    check_name,
    check_sample,
    json_roundtrip,
    norm_attrs,
    norm_per_frame,
)
from labrig.archive.records import (
    ANALYSIS_SYSTEM_ATTRS,
    CAPTURE_SYSTEM_ATTRS,
    FORMAT_VERSION,
    META_DIGEST_ATTR,
    AnalysisMeta,
    CaptureMeta,
    Problem,
    SessionState,
    StepRecord,
    Store,
    array_checksum,
    combine_digests,
    frame_digests,
    utc_now,
)
from labrig.errors import ArchiveError, InputError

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

    def __init__(self, session: Session, meta: CaptureMeta) -> None:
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

    def __init__(self, store: Store, state: SessionState, *, writable: bool) -> None:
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
        rec = json_roundtrip(rec)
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
        self._commit({"op": "status", "status": status, "reason": reason, "time": utc_now()})

    # -- instruments and samples ---------------------------------------------------------------------
    def add_instrument(self, name: str, identity: Mapping[str, Any]) -> None:
        """Record a device's identity (driver, model, serial, firmware, port, ...). Re-adding a name
        replaces its identity (a device re-identified after a reconnect)."""
        self._check_writable()
        check_name(name, "instrument name")
        ident = norm_attrs(identity, "identity", reserved=frozenset({"NX_class", META_DIGEST_ATTR}))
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
        norm = check_sample(sample_id, kind, attrs)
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

    def begin_step(self, step_id: str, *, keep_partial: bool = False, continue_attempt: bool = False) -> None:
        """Mark a step running. A step that was running (interrupted) or failed may be begun again; the
        captures of the unfinished attempt are then marked superseded (kept in the file, hidden from
        :meth:`captures`) unless ``keep_partial``. ``continue_attempt``: continue that attempt instead (a
        resume inside the step): its captures stay and new ones join it, with the same attempt number."""
        self._check_writable()
        rec = self.step(step_id)
        cur = self.current_step
        if cur is not None and cur != step_id:
            raise ArchiveError(f"step {cur!r} is still running; finish it before beginning {step_id!r}",
                               path=self._path_str)
        if rec.status in ("done", "skipped"):
            raise ArchiveError(f"step {step_id!r} is already {rec.status}; resume at session.next_step "
                               f"({self.next_step!r})", path=self._path_str)
        if continue_attempt and rec.status in ("running", "failed") and rec.attempts > 0:
            self._commit({"op": "step", "id": step_id, "status": "running", "reason": None, "started": rec.started,
                          "finished": None, "attempts": rec.attempts})
            return
        if not keep_partial:
            stale = [c.name for c in self._state.captures.values()
                     if c.step == step_id and not c.superseded]
            if stale:
                self._commit({"op": "supersede", "names": stale, "step": step_id, "time": utc_now()})
        self._commit({"op": "step", "id": step_id, "status": "running", "reason": None, "started": utc_now(),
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
                      "finished": utc_now(), "attempts": rec.attempts})

    # -- captures -----------------------------------------------------------------------------------
    def add_capture(self, kind: str, frames: np.ndarray, per_frame: Mapping[str, Sequence[Any]], *,
                    sample: str | None, step: str, attrs: Mapping[str, Any] | None = None,
                    calibration: tuple[str, Mapping[str, Any]] | None = None) -> str:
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
        calibration : (name, values) of a calibration committed in the capture's own journal record, so that
            a kill leaves both or neither (as :meth:`set_calibration`).

        Returns
        -------
        str
            The capture name. When this returns the capture is committed: it survives a kill.
        """
        self._check_writable()
        kind = check_name(kind, "capture kind", KIND_RE)
        frames = check_frames(frames)
        n = frames.shape[0]
        pf = norm_per_frame(per_frame, n)
        rec_step = self.step(step)
        if rec_step.status != "running":
            raise ArchiveError(f"step {step!r} is {rec_step.status}; captures belong to the running step "
                               f"(begin_step({step!r}) first)", path=self._path_str)
        if sample is not None and sample not in self._state.samples:
            raise ArchiveError(f"no sample {sample!r}; add_sample it first (samples: "
                               f"{list(self._state.samples)})", path=self._path_str)
        uattrs = norm_attrs(attrs, "attrs", reserved=CAPTURE_SYSTEM_ATTRS)
        cal = None if calibration is None else self._calibration_record(*calibration)
        seq = self._state.next_seq
        name = f"{seq:04d}_{kind}"
        meta = CaptureMeta(name=name, seq=seq, kind=kind, sample=sample, step=step, attrs=uattrs, checksum="",
                            n_frames=n, frame_shape=list(frames.shape[1:]),
                            per_frame_checksum={k: array_checksum(v) for k, v in pf.items()}, created=utc_now(),
                            attempt=rec_step.attempts)
        context = []
        if sample is not None:
            sattrs = self._state.samples[sample]
            context.append({"op": "sample", "id": sample, "kind": sattrs["kind"],
                            "attrs": {k: v for k, v in sattrs.items() if k != "kind"}})
        meta.checksum, meta.part = self._store.write_capture(meta, frames, pf, context)
        self._commit({"op": "capture", **meta.__dict__} | ({} if cal is None else {"calibration": cal}))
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
        self._commit({"op": "calibration", **self._calibration_record(name, values), "time": utc_now()})

    def _calibration_record(self, name: str, values: Mapping[str, Any]) -> dict[str, Any]:
        if not isinstance(name, str) or not name:
            raise InputError("must be a non-empty string like 'polarizer'", name="name")
        for seg in name.split("/"):
            check_name(seg, "calibration name")
        return {"name": name, "values": norm_attrs(values, "values", reserved=frozenset({"NX_class",
                                                                                          META_DIGEST_ATTR}))}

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
            check_name(seg, "analysis path segment")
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
        arr = check_arrays(arrays, allow_nonfinite)
        for other, m in self._state.analyses.items():
            if path.startswith(other + "/") and path[len(other) + 1:].split("/")[0] in m.arrays_checksum:
                raise InputError(f"analysis {other!r} has an array named like a part of {path!r}; choose another "
                                 "path", name="path")
            if other.startswith(path + "/") and other[len(path) + 1:].split("/")[0] in arr:
                raise InputError(f"an array name clashes with analysis {other!r} below {path!r}; rename it",
                                 name="arrays")
        uattrs = norm_attrs(attrs, "attrs", reserved=ANALYSIS_SYSTEM_ATTRS)
        meta = AnalysisMeta(path=path, attrs=uattrs, sources=srcs, fingerprint=fingerprint,
                             arrays_checksum={k: array_checksum(v) for k, v in arr.items()}, created=utc_now())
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

    def _verify_capture(self, store: Store, m: CaptureMeta) -> list[Problem]:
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
