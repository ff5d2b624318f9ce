"""The archive's records and checksums, shared by the session and its stores (no store imports the session).

The metadata of a capture and of an analysis as journalled and stored, the state a session is replayed
into, the step record and the problem report, and the XXH3-128 digests every store and ``verify`` use.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import xxhash

from labrig.errors import ArchiveError

FORMAT_VERSION = 2  # 2: XXH3-128 checksums (attributes ``xxh3``); 1 (labrig 0.1.0) had SHA-256
#: The attribute holding each HDF5 object's metadata digest (labrig.archive.h5meta).
META_DIGEST_ATTR = "labrig_meta_xxh3"
#: Capture attributes the archive sets itself; user ``attrs`` may not use them.
CAPTURE_SYSTEM_ATTRS = frozenset({META_DIGEST_ATTR, "NX_class", "signal", "kind", "seq", "sample", "step", "xxh3",
                                  "n_frames",
                                  "created", "attempt", "superseded", "frame_shape"})
#: Analysis attributes the archive sets itself.
ANALYSIS_SYSTEM_ATTRS = frozenset({META_DIGEST_ATTR, "NX_class", "sources", "fingerprint", "created", "arrays"})


def utc_now() -> str:
    """UTC time, ISO 8601 with milliseconds (``2026-12-13T09:00:00.123+00:00``)."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _digest(data: Any) -> bytes:
    """XXH3-128 digest (16 bytes) of a contiguous buffer."""
    return xxhash.xxh3_128(memoryview(data).cast("B")).digest()


def frame_digest(frame: np.ndarray) -> bytes:
    """XXH3-128 digest (16 bytes) of one frame's bytes (uint16 little-endian, C order)."""
    return _digest(np.ascontiguousarray(frame, dtype="<u2"))


def frame_digests(frames: np.ndarray, *, workers: int = 1) -> list[bytes]:
    """XXH3-128 digest of each frame's bytes (uint16 little-endian, C order); ``workers`` threads hash
    frames in parallel (each holds the GIL only while it hashes one frame)."""
    a = np.asarray(frames)
    if workers > 1 and a.shape[0] > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers) as ex:
            return list(ex.map(frame_digest, a))
    return [frame_digest(f) for f in a]


def combine_digests(digests: Sequence[bytes]) -> str:
    """A capture's checksum (hex): XXH3-128 of its frames' XXH3-128 digests, concatenated in frame order."""
    return _digest(b"".join(digests)).hex()


def frames_checksum(frames: np.ndarray, *, workers: int = 1) -> str:
    """The capture checksum of ``frames`` (n, H, W[, 3]): XXH3-128 over the per-frame XXH3-128 digests of the
    frame bytes (uint16 little-endian, C order). Hashing frame by frame lets the digests be computed in
    parallel while the frames are written, and lets verify name the damaged frame."""
    return combine_digests(frame_digests(frames, workers=workers))


def array_checksum(a: np.ndarray) -> str:
    """XXH3-128 (hex) of an array's values: little-endian C-order bytes; strings as their UTF-8 JSON list."""
    a = np.asarray(a)
    if a.dtype.kind in "US":
        return _digest(json.dumps([str(x) for x in a.ravel().tolist()]).encode()).hex()
    return _digest(np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).reshape(-1).view(np.uint8)).hex()


# ------------------------------------------------------------------------------------------------------
# records


@dataclass(frozen=True)
class StepRecord:
    """One protocol step as the archive knows it.

    Attributes
    ----------
    id : step id from the protocol.
    status : "pending", "running", "done", "skipped" or "failed".
    reason : why a step was skipped or failed (None otherwise).
    started, finished : UTC ISO 8601 times of the last attempt's start and end (None if not yet).
    attempts : how many times the step was begun (more than 1 after a resume).
    """

    id: str
    status: str = "pending"
    reason: str | None = None
    started: str | None = None
    finished: str | None = None
    attempts: int = 0

    @property
    def finished_ok(self) -> bool:
        """True when nothing is left to do for this step (done or skipped)."""
        return self.status in ("done", "skipped")


@dataclass(frozen=True)
class Problem:
    """One piece of damage found by :meth:`Session.verify`: ``where`` (HDF5 path or file) and ``message``."""

    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass
class CaptureMeta:
    """A capture's metadata as journalled and stored (the frames themselves are in the store)."""

    name: str
    seq: int
    kind: str
    sample: str | None
    step: str
    attrs: dict[str, Any]
    checksum: str | None  # None until consolidation when the session checksums at close
    n_frames: int
    frame_shape: list[int]
    per_frame_checksum: dict[str, str]
    created: str
    attempt: int
    superseded: bool = False
    part: str | None = None  # HDF5 store: file in the side folder, or None when in the main file


@dataclass
class AnalysisMeta:
    """An analysis's metadata as journalled and stored (its arrays are in the store)."""

    path: str
    attrs: dict[str, Any]
    sources: list[str]
    fingerprint: str
    arrays_checksum: dict[str, str]
    created: str
    part: str | None = None


@dataclass
class SessionState:
    """Everything but the bulk arrays; identical for both stores."""

    header: dict[str, Any]
    status: str = "running"
    status_reason: str | None = None
    instruments: dict[str, dict[str, Any]] = field(default_factory=dict)
    samples: dict[str, dict[str, Any]] = field(default_factory=dict)
    steps: dict[str, StepRecord] = field(default_factory=dict)
    captures: dict[str, CaptureMeta] = field(default_factory=dict)
    calibrations: dict[str, dict[str, Any]] = field(default_factory=dict)
    analyses: dict[str, AnalysisMeta] = field(default_factory=dict)

    @property
    def next_seq(self) -> int:
        return 1 + max((c.seq for c in self.captures.values()), default=0)

    def apply(self, rec: Mapping[str, Any]) -> None:
        """Apply one journal record (see :meth:`Session._commit`)."""
        op = rec["op"]
        if op == "status":
            self.status, self.status_reason = rec["status"], rec.get("reason")
        elif op == "instrument":
            self.instruments[rec["name"]] = dict(rec["identity"])
        elif op == "sample":
            self.samples[rec["id"]] = {"kind": rec["kind"], **rec["attrs"]}
        elif op == "step":
            self.steps[rec["id"]] = StepRecord(rec["id"], rec["status"], rec.get("reason"), rec.get("started"),
                                               rec.get("finished"), int(rec.get("attempts", 0)))
        elif op == "capture":
            m = CaptureMeta(**{k: v for k, v in rec.items() if k not in ("op", "calibration")})
            self.captures[m.name] = m
            cal = rec.get("calibration")
            if cal is not None:  # committed with the capture, in the same journal record (Session.add_capture)
                self.calibrations[cal["name"]] = dict(cal["values"])
        elif op == "supersede":
            for name in rec["names"]:
                self.captures[name].superseded = True
        elif op == "calibration":
            self.calibrations[rec["name"]] = dict(rec["values"])
        elif op == "analysis":
            a = AnalysisMeta(**{k: v for k, v in rec.items() if k != "op"})
            self.analyses[a.path] = a
        else:
            raise ArchiveError(f"unknown journal record {op!r}; this file was written by a newer labrig, "
                               "upgrade to read it")


class Store(Protocol):
    """What a session needs of its storage; implemented by the HDF5 store (labrig.archive.store_hdf5) and the
    memory store (labrig.archive.store_memory)."""

    @property
    def path(self) -> Path | None: ...  # the file (None in memory)

    interrupted: bool  # found as left by a writer that did not close it
    notes: list[str]  # what opening set aside (torn journal lines, uncommitted parts)

    def append(self, rec: dict[str, Any]) -> None: ...

    def write_capture(self, meta: CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray],
                      context: list[dict[str, Any]] | None = None) -> tuple[str | None, str | None]: ...

    def write_analysis(self, meta: AnalysisMeta, arrays: dict[str, np.ndarray]) -> str | None: ...

    def read_frames(self, meta: CaptureMeta, index: int | None) -> np.ndarray: ...

    def read_frame_digests(self, meta: CaptureMeta) -> list[str] | None: ...

    def read_per_frame(self, meta: CaptureMeta) -> dict[str, np.ndarray]: ...

    def read_analysis(self, meta: AnalysisMeta) -> dict[str, np.ndarray]: ...

    def structure_problems(self) -> list[Problem]: ...

    def close(self, state: SessionState, *, consolidate: bool) -> None: ...
