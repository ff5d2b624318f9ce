"""Recovering a session whose side journal is damaged, cut or gone, from its self-describing parts.

Every committed part in ``SESSION.h5.wal/parts/`` carries the journal record that committed it and the
session it belongs to (session uuid, the generation of SESSION.h5 it extends, the journal id): in the
trailer of a raw ``.frames`` part, as JSON attributes ``labrig_record`` / ``labrig_owner`` of an ``.h5``
part. So the captures and analyses survive the loss of the journal; what does not survive is what only the
journal says:

- whether a step finished (its ``step`` records): a step that was begun, or holds recovered captures, and
  has no surviving record of its end, is marked failed with the reason, so a resume takes it again (its
  captures stay in the file, superseded); a step recorded done or skipped stays so;
- which captures an interrupted attempt left (``supersede`` records): inferred from the attempt number each
  capture carries (``begin_step`` supersedes every capture of an earlier attempt of the step);
- calibrations written after the damage: the laser energy delivered is rebuilt as the larger of the last
  surviving record and the energy of the archived laser frames (power x exposure of every frame with the
  laser on), a lower bound when metering shots were not archived; other lost calibrations are named.

Functions here read; :class:`labrig.archive.store_hdf5.Hdf5Store` decides and writes.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from labrig.archive.h5layout import from_h5, read_analysis_arrays, read_per_frame_group
from labrig.archive.records import SessionState, StepRecord, array_checksum, combine_digests, frame_digests, utc_now
from labrig.archive.wal import decode_per_frame, read_raw_frames, read_raw_trailer

PART_SUFFIXES = (".frames", ".h5")


@dataclass
class PartInfo:
    """What a part file says of itself: the record that commits it, its owner, or why it cannot be used."""

    file: str
    record: dict[str, Any] | None = None
    owner: dict[str, Any] | None = None
    context: list[dict[str, Any]] = field(default_factory=list)  # records it depends on (its sample's)
    problem: str | None = None
    laser_mj: float = 0.0  # energy of its frames with the laser on (captures)

    @property
    def name(self) -> str:
        if self.record is None:
            return self.file
        return str(self.record.get("name") or self.record.get("path") or self.file)


@dataclass
class SalvagePlan:
    """How a damaged side folder is folded into the file (see the module docstring)."""

    reason: str
    recovered: list[str] = field(default_factory=list)  # captures and analyses rebuilt from their parts
    uncertain_steps: list[str] = field(default_factory=list)
    unusable: list[str] = field(default_factory=list)  # parts that cannot be recovered, with why
    lost_lines: int = 0
    laser_mj: float | None = None
    kept: str | None = None  # after the salvage: where the damaged side folder was set aside

    def summary(self) -> str:
        bits = [f"{len(self.recovered)} capture(s)/analysis(es) recoverable from their parts"
                + (f" ({', '.join(self.recovered[:8])}{', ...' if len(self.recovered) > 8 else ''})"
                   if self.recovered else "")]
        if self.uncertain_steps:
            bits.append("whether step(s) " + ", ".join(self.uncertain_steps) + " finished is unknown without the "
                        "journal: salvage marks them failed, so a resume takes them again")
        if self.unusable:
            bits.append(f"{len(self.unusable)} part(s) unusable: " + "; ".join(self.unusable))
        return "; ".join(bits)


def journal_lines(data: bytes) -> tuple[list[dict[str, Any]], int, bool]:
    """Every journal line whose CRC and JSON hold, wherever the damage is: (records, number of damaged
    lines, whether line 1 is a sound header). A last line without its newline is a torn tail, not damage."""
    recs: list[dict[str, Any]] = []
    bad = 0
    header_ok = False
    lines = data.split(b"\n")
    for i, raw in enumerate(lines[:-1]):  # the last piece has no newline: torn or empty
        body, _, crc = raw.rpartition(b"\t")
        rec = None
        try:
            if crc and int(crc, 16) == zlib.crc32(body):
                rec = json.loads(body)
        except ValueError:
            rec = None
        if not isinstance(rec, dict) or "op" not in rec:
            bad += 1
            continue
        if i == 0 and rec.get("op") == "journal":
            header_ok = True
        recs.append(rec)
    return recs, bad, header_ok


def laser_mj(per_frame: dict[str, np.ndarray]) -> float:
    """Energy of a capture's frames with a laser on (mW x s = mJ)."""
    if not {"laser_on", "laser_mw", "exposure_s"} <= set(per_frame):
        return 0.0
    on = np.asarray(per_frame["laser_on"], dtype=bool)
    return float(np.sum(np.asarray(per_frame["laser_mw"], float)[on] * np.asarray(per_frame["exposure_s"], float)[on]))


def read_part(path: Path) -> PartInfo:
    """Read a part's self-description and check its content against its own digests."""
    info = PartInfo(path.name)
    try:
        if path.name.endswith(".frames"):
            trailer, _ = read_raw_trailer(path)
            info.record, info.owner = trailer.get("record"), trailer.get("owner")
            info.context = list(trailer.get("context") or [])
            per_frame = decode_per_frame(trailer["per_frame"])
            stored = trailer.get("frame_digests")
            if stored is not None:
                frames = read_raw_frames(path, None)
                digests = frame_digests(frames)
                if [d.hex() for d in digests] != list(stored):
                    info.problem = "its frames no longer match their digests (damaged)"
                elif info.record is not None and info.record.get("checksum") not in (None, combine_digests(digests)):
                    info.problem = "its checksum does not match its frames (damaged)"
            info.laser_mj = laser_mj(per_frame)
        else:
            with h5py.File(path, "r") as f:
                rec, own = f.attrs.get("labrig_record"), f.attrs.get("labrig_owner")
                info.record = None if rec is None else json.loads(from_h5(rec))
                info.owner = None if own is None else json.loads(from_h5(own))
                info.context = json.loads(from_h5(f.attrs.get("labrig_context", "[]")))
                if "capture" in f:
                    g = f["capture"]
                    frames = np.asarray(g["frames"][()])
                    if "frames_xxh3" in g and [d.hex() for d in frame_digests(frames)] != \
                            [x.decode() for x in g["frames_xxh3"][()]]:
                        info.problem = "its frames no longer match their digests (damaged)"
                    info.laser_mj = laser_mj(read_per_frame_group(g))
                elif "analysis" in f:
                    arrays = read_analysis_arrays(f["analysis"])
                    want = (info.record or {}).get("arrays_checksum", {})
                    if any(k in want and array_checksum(v) != want[k] for k, v in arrays.items()):
                        info.problem = "its arrays no longer match their checksums (damaged)"
                else:
                    info.problem = "holds neither a capture nor an analysis"
    except Exception as err:  # a damaged part surfaces as ArchiveError, h5py/OS or JSON errors of many kinds
        info.problem = f"cannot be read ({type(err).__name__}: {err})"
    rec = info.record
    if info.problem is None and (rec is None or info.owner is None):
        info.problem = "does not describe itself (written by an older labrig); recover it by hand"
    elif info.problem is None and rec is not None and (rec.get("op") not in ("capture", "analysis")
                                                       or rec.get("part") != path.name):
        info.problem = "its record does not name this file"
    return info


def part_files(parts: Path) -> list[Path]:
    """Committed part files (complete, renamed into place) in a side folder, in name order."""
    if not parts.is_dir():
        return []
    return sorted(p for p in parts.iterdir() if p.is_file() and p.name.endswith(PART_SUFFIXES))


def rebuild(state: SessionState, trusted: list[dict[str, Any]], parts: list[PartInfo], plan: SalvagePlan,
            frames_mj: Callable[[SessionState], float], present: set[str]) -> None:
    """Apply the surviving records and the recovered parts to ``state`` (the file's), then settle what only
    the journal knew: step outcomes, supersession, the laser energy and the session status. ``present``:
    the part files that exist (a record whose part is gone is reported, not kept)."""
    referenced: set[str] = set()
    for rec in trusted:
        if rec.get("part") and rec["part"] not in present:
            plan.unusable.append(f"{rec['part']}: committed in the journal, but the file is missing")
            continue
        try:
            state.apply(rec)
        except (KeyError, TypeError, ValueError):
            plan.lost_lines += 1
            continue
        if rec.get("part"):
            referenced.add(str(rec["part"]))
    orphans = [(p, p.record) for p in parts if p.record is not None and p.file not in referenced]
    orphans.sort(key=lambda pr: (pr[1]["op"] != "capture", pr[1].get("seq", 0), pr[1].get("created", "")))
    for p, rec in orphans:
        if rec["op"] == "capture" and rec["name"] in state.captures:
            plan.unusable.append(f"{p.file}: a capture named {rec['name']} is already in the session")
            continue
        if rec["op"] == "analysis" and rec["path"] in state.analyses and \
                state.analyses[rec["path"]].created >= rec.get("created", ""):
            continue  # replaced by a later analysis of the same path
        if rec["op"] == "capture" and rec["step"] not in state.steps:
            plan.unusable.append(f"{p.file}: its step {rec['step']!r} is not one of the session's")
            continue
        for dep in p.context:  # its sample, when the record that added it was lost with the journal
            if dep.get("op") == "sample" and dep.get("id") not in state.samples:
                state.apply(dep)
        state.apply(rec)
        plan.recovered.append(p.name)
    # supersession: begin_step marks every capture of an earlier attempt of its step superseded
    for sid, r in state.steps.items():
        caps = [c for c in state.captures.values() if c.step == sid]
        latest = max([r.attempts, *(c.attempt for c in caps)])
        for c in caps:
            if c.attempt < latest:
                c.superseded = True
        if not r.finished_ok and (r.status != "pending" or caps):
            if r.status != "failed":
                plan.uncertain_steps.append(sid)
            state.steps[sid] = StepRecord(sid, "failed", r.reason if r.status == "failed" else
                                          "salvaged from a damaged journal: whether this step finished is unknown;"
                                          " its captures are kept and a resume takes it again",
                                          r.started, r.finished or utc_now(), latest)
    old = state.calibrations.get("laser_energy", {})
    plan.laser_mj = max(float(old.get("mj", 0.0)), frames_mj(state))
    state.calibrations["laser_energy"] = {"mj": plan.laser_mj, "salvaged": True}
    state.calibrations["salvage"] = {"time": utc_now(), "reason": plan.reason, "recovered": plan.recovered,
                                     "uncertain_steps": plan.uncertain_steps, "lost_lines": plan.lost_lines}
    state.status = "aborted"
    state.status_reason = f"salvaged after journal damage ({plan.reason})"
