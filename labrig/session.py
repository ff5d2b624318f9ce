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
hash is as sure (a 2^-128 chance of missing it) and many times faster than SHA-256, so hashing costs less
than writing the frames and ``add_capture`` keeps pace with ``ndarray.tofile``. ``xxh128sum`` gives a frame's
digest from its raw bytes. Texts (protocol, rig) keep SHA-256. ``bench/archive_throughput.py`` measures the
write and the hashes; figures, dated, are in docs/benchmarks.md.

Modules: this one creates and opens sessions; :mod:`labrig.archive.core` holds :class:`Session` and
:class:`Capture`, :mod:`labrig.archive.checks` the input checks, :mod:`labrig.archive.records` the records,
checksums and the ``Store`` protocol that :mod:`labrig.archive.store_hdf5` and :mod:`labrig.archive.store_memory` implement.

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

import hashlib
import json
import platform
import socket
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from labrig import __version__
from labrig.archive.checks import (  # re-exported: the checks live in labrig.archive.checks
    COMPRESSIONS,
    FORBIDDEN_SAMPLE_KEYS,
    SAMPLE_KINDS,
    SESSION_STATUSES,
    STEP_STATUSES,
    check_name,
    check_subject_code,
)
from labrig.archive.core import Capture, Session  # re-exported: the contract lives in labrig.archive.core
from labrig.archive.records import (  # re-exported: the records and checksums live in labrig.archive.records
    FORMAT_VERSION,
    AnalysisMeta,
    CaptureMeta,
    Problem,
    SessionState,
    StepRecord,
    Store,
    array_checksum,
    combine_digests,
    frame_digests,
    frames_checksum,
    utc_now,
)
from labrig.errors import InputError

if TYPE_CHECKING:  # the salvage module needs h5py, which opening no session should load
    from labrig.archive.salvage import SalvagePlan

__all__ = [
    "FORMAT_VERSION", "SESSION_STATUSES", "STEP_STATUSES", "SAMPLE_KINDS", "FORBIDDEN_SAMPLE_KEYS",
    "COMPRESSIONS", "StepRecord", "Capture", "Problem", "Session", "MemorySession", "create_session",
    "open_session", "salvage_session", "check_subject_code", "frames_checksum", "array_checksum", "frame_digests",
    "combine_digests", "CaptureMeta", "AnalysisMeta", "Store",
]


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
    ids = [check_name(s, "step id") for s in steps]
    if len(set(ids)) != len(ids):
        dup = sorted({s for s in ids if ids.count(s) > 1})
        raise InputError(f"step ids must be unique; repeated: {dup}", name="steps")
    try:
        extra_n = json.loads(json.dumps(dict(extra or {}), allow_nan=False))
    except (TypeError, ValueError) as err:
        raise InputError(f"must be JSON-serialisable with finite numbers ({err})", name="extra") from None
    created = utc_now()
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


def _initial_state(header: dict[str, Any]) -> SessionState:
    st = SessionState(header={k: v for k, v in header.items() if k != "steps"})
    st.steps = {s: StepRecord(s) for s in header["steps"]}
    return st


class MemorySession(Session):
    """A session held in memory, with the same behaviour as the HDF5 one (for tests and dry runs).

    Parameters are those of :func:`create_session` without ``path`` and the storage options.
    """

    def __init__(self, *, protocol: str, protocol_text: str, operator: str, rig_toml: str, steps: list[str],
                 sim_config: str | None = None, seed: int | None = None, extra: dict | None = None) -> None:
        from labrig.archive.store_memory import MemoryStore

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
    from labrig.archive.store_hdf5 import Hdf5Store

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
    from labrig.archive.store_hdf5 import Hdf5Store

    if mode not in ("r", "a"):
        raise InputError(f"{mode!r}; use 'r' (read) or 'a' (append/resume)", name="mode")
    _check_options(compression, live_compression, checksum)
    store, state = Hdf5Store.open(Path(path), writable=(mode == "a"), compression=compression,
                                  live_compression=live_compression, durable=durable, workers=workers,
                                  checksum=checksum)
    return Session(store, state, writable=(mode == "a"))


def salvage_session(path: str | Path, *, durable: bool = True, workers: int | None = None) -> SalvagePlan:
    """Fold what is intact in a session's damaged side folder into its file; returns the plan it followed
    (:class:`labrig.archive.salvage.SalvagePlan`: what was recovered, which steps' outcome is unknown, what could
    not be used, where the side folder was set aside).

    Used when the journal in ``SESSION.h5.wal/`` is damaged, cut or missing (``open_session(path, "a")``
    then refuses): every committed part carries its own record, so captures and analyses are recovered
    without it; steps whose end the journal no longer shows are marked failed (a resume takes them again),
    and the session is marked aborted with the reason. The consolidated copy is read back and checked
    before it replaces the file; the side folder is then renamed aside, not deleted. Raises ArchiveError
    when the journal is intact (nothing to salvage) or the copy does not check out (nothing changed).
    """
    from labrig.archive.store_hdf5 import Hdf5Store

    store, state = Hdf5Store.open(Path(path), writable=True, compression="gzip", live_compression="none",
                                  durable=durable, workers=workers, salvage=True)
    plan = store.salvage_plan
    assert plan is not None  # open(salvage=True) refuses an intact journal
    store.close(state, consolidate=True)
    plan.kept = None if store.kept_wal is None else str(store.kept_wal)
    return plan
