"""In-memory store behind :class:`labrig.session.MemorySession`.

It keeps the journal records (as the HDF5 store writes them, JSON round-tripped by the session) and copies
of the bulk arrays. Reads return copies, so a caller cannot change what was archived.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from labrig.archive.records import AnalysisMeta, CaptureMeta, Problem, SessionState, frames_checksum


class MemoryStore:
    """Records and arrays in dictionaries; nothing touches the disk."""

    path: Path | None = None
    interrupted = False

    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []
        self._frames: dict[str, np.ndarray] = {}
        self._per_frame: dict[str, dict[str, np.ndarray]] = {}
        self._analyses: dict[str, dict[str, np.ndarray]] = {}
        self.notes: list[str] = []

    def append(self, rec: dict[str, Any]) -> None:
        self.records.append(rec)

    def write_capture(self, meta: CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray],
                      context: list[dict[str, Any]] | None = None) -> tuple[str, str | None]:
        stored = np.array(frames, dtype=np.uint16, copy=True)
        stored.flags.writeable = False
        self._frames[meta.name] = stored
        self._per_frame[meta.name] = {k: v.copy() for k, v in per_frame.items()}
        return frames_checksum(stored), None

    def read_frames(self, meta: CaptureMeta, index: int | None) -> np.ndarray:
        a = self._frames[meta.name]
        return a.copy() if index is None else a[index].copy()

    def read_frame_digests(self, meta: CaptureMeta) -> list[str] | None:
        return None  # nothing separate to compare with in memory

    def read_per_frame(self, meta: CaptureMeta) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._per_frame[meta.name].items()}

    def write_analysis(self, meta: AnalysisMeta, arrays: dict[str, np.ndarray]) -> str | None:
        self._analyses[meta.path] = {k: v.copy() for k, v in arrays.items()}
        return None

    def read_analysis(self, meta: AnalysisMeta) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._analyses[meta.path].items()}

    def structure_problems(self) -> list[Problem]:
        return []

    def close(self, state: SessionState, *, consolidate: bool) -> None:
        """Nothing to write; the arrays stay readable only while the session is open."""
