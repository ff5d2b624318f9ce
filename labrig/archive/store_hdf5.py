"""HDF5 store behind :func:`labrig.session.create_session` and :func:`labrig.session.open_session`.

On disk a session is ``SESSION.h5`` (the consolidated file, only ever replaced whole by ``rename``) and,
while it is open for writing or after a kill, a side folder ``SESSION.h5.wal/``: a journal of JSON lines and
one part file per committed capture or analysis. Their formats are in :mod:`labrig.archive.wal`, the layout of
SESSION.h5 in :mod:`labrig.archive.h5layout`; this module holds the store that writes, replays and consolidates them.

Each part also describes itself: the journal record that commits it, the session it belongs to (uuid,
generation, journal id) and the records it depends on (its sample's), in the raw trailer or as root
attributes ``labrig_record``, ``labrig_owner``, ``labrig_context`` of an ``.h5`` part. A damaged, cut or
missing journal then loses no committed capture: opening to write refuses and names ``labrig salvage``,
which rebuilds the session from the parts (labrig.archive.salvage). A healthy journal with one part it does not
name is what a kill between the part's rename and its journal line leaves; that part is dropped.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from labrig import __version__
from labrig.archive import h5meta
from labrig.archive.h5layout import (
    compression_of,
    describe_part,
    from_h5,
    header_sections,
    load_file,
    read_analysis_arrays,
    read_per_frame_group,
    write_analysis_group,
    write_capture_group,
    write_header,
)
from labrig.archive.records import (
    AnalysisMeta,
    CaptureMeta,
    Problem,
    SessionState,
    array_checksum,
    frames_checksum,
    utc_now,
)
from labrig.archive.salvage import PartInfo, SalvagePlan, journal_lines, laser_mj, part_files, read_part, rebuild
from labrig.archive.wal import (
    RAW_SUFFIX,
    capture_record,
    decode_per_frame,
    journal_line,
    read_journal,
    read_raw_frames,
    read_raw_trailer,
    write_raw_part,
)
from labrig.errors import ArchiveError

try:
    import fcntl
except ImportError:  # Windows: one writer at a time is then not enforced
    fcntl = None  # type: ignore[assignment]


def _lock(fd: int) -> None:
    """Take the journal's exclusive lock (released by the kernel when the process dies)."""
    if fcntl is not None:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


# ------------------------------------------------------------------------------------------------------
# small helpers


def replace_atomically(tmp: Path, dest: Path, *, durable: bool, synced: bool = False, sync_folder: bool = True
                       ) -> None:
    """The one atomic-write sequence: a complete ``tmp`` is fsynced (unless ``synced`` already), renamed over
    ``dest`` (atomic on POSIX and Windows), and with ``sync_folder`` the folder is fsynced so that the rename
    survives a power cut. ``durable=False`` skips the fsyncs (a SIGKILL is survived either way)."""
    if durable and not synced:
        fsync_path(tmp)
    os.replace(tmp, dest)
    if durable and sync_folder:
        fsync_path(dest.parent)


def fsync_path(p: Path) -> None:
    """fsync a file or a folder by path (the folder's, so that a rename in it survives a power cut)."""
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Hdf5Store:
    """One session file and its side folder; see the module docstring."""

    def __init__(self, path: Path, *, writable: bool, compression: str, live_compression: str, durable: bool,
                 workers: int | None, checksum: str = "capture") -> None:
        self.path = path
        self.wal = path.with_name(path.name + ".wal")
        self.parts = self.wal / "parts"
        self.journal = self.wal / "journal.jsonl"
        self.writable = writable
        self.compression = compression
        self.live_compression = live_compression
        self.checksum = checksum
        self.durable = durable
        self.workers = max(1, workers if workers is not None else min(8, os.cpu_count() or 1))
        self.base: Any = None
        self.fd: int | None = None
        self.journal_id: str | None = None
        self.session_uuid = ""
        self.generation = 0
        self.n_records = 0
        self.interrupted = False
        self.salvaging = False  # open(salvage=True): a damaged side folder is folded in at close
        self.salvage_plan: SalvagePlan | None = None
        self.kept_wal: Path | None = None  # after a salvage: where the side folder was set aside
        self.notes: list[str] = []
        self.problems: list[Problem] = []
        #: header_sections of the state as the file holds it (at its creation, or as read with no problem found):
        #: a consolidation leaves the sections the state still has as they are (_unchanged)
        self.header_as_stored: dict[str, bytes] | None = None

    # -- creation and opening ---------------------------------------------------------------------------
    @classmethod
    def create(cls, path: Path, state: SessionState, *, compression: str, live_compression: str, durable: bool,
               workers: int | None, checksum: str = "capture") -> Hdf5Store:
        self = cls(path, writable=True, compression=compression, live_compression=live_compression,
                   durable=durable, workers=workers, checksum=checksum)
        if path.exists() or self.wal.exists():
            raise ArchiveError("already exists; choose a new path, or resume it with open_session(path, 'a')",
                               path=str(path))
        if not path.parent.is_dir():
            raise ArchiveError(f"folder {path.parent} does not exist; create it first", path=str(path))
        self.session_uuid = uuid.uuid4().hex
        tmp = path.with_name(path.name + ".creating.tmp")
        try:
            with h5py.File(tmp, "w", libver=h5meta.LIBVER) as f:
                write_header(f, state)
                f.attrs["session_uuid"] = self.session_uuid
                f.attrs["generation"] = np.int64(0)
                h5meta.stamp(f)
            replace_atomically(tmp, path, durable=durable)
            self.header_as_stored = header_sections(state)
        except BaseException:  # Ctrl-C or an error before the session exists: no half-made file is left
            tmp.unlink(missing_ok=True)
            raise
        self._start_journal()
        self.base = h5py.File(path, "r")
        return self

    @classmethod
    def open(cls, path: Path, *, writable: bool, compression: str, live_compression: str, durable: bool,
             workers: int | None, checksum: str = "capture", salvage: bool = False) -> tuple[Hdf5Store, SessionState]:
        self = cls(path, writable=writable, compression=compression, live_compression=live_compression,
                   durable=durable, workers=workers, checksum=checksum)
        self.salvaging = salvage and writable
        if not path.exists():
            hint = f" (but {self.wal.name} is there: the file was moved or deleted)" if self.wal.exists() else ""
            raise ArchiveError(f"no such session file{hint}; check the path", path=str(path))
        try:
            self.base = h5py.File(path, "r")
        except Exception as err:  # h5py raises OSError, and others on a damaged superblock
            raise ArchiveError(f"cannot be opened as HDF5 ({err}); the file is damaged or not a session",
                               path=str(path)) from None
        try:
            try:
                state, self.problems = load_file(self.base, str(path))
                if not self.problems:  # (before the journal's replay: what the file holds)
                    self.header_as_stored = header_sections(state)
                self.session_uuid = str(from_h5(self.base.attrs.get("session_uuid", "")))
                self.generation = int(self.base.attrs.get("generation", 0))
                absorbed = str(from_h5(self.base.attrs.get("absorbed_journal", "")))
            except ArchiveError:
                raise
            except Exception as err:  # damaged metadata surfaces as h5py OSError/RuntimeError/KeyError/...
                where = next((str(p) for p in h5meta.check(self.base)[:1]), "its metadata")
                raise ArchiveError(f"is damaged and cannot be read ({type(err).__name__}: {err}) at {where}; "
                                   "run labrig verify for the full list, restore it from a backup",
                                   path=str(path)) from None
            if writable:
                for leftover in (path.with_name(path.name + ".creating.tmp"),
                                 path.with_name(path.name + ".consolidating.tmp")):
                    leftover.unlink(missing_ok=True)
            if self.wal.exists():
                self._replay(state, absorbed)
            if self.salvaging:
                if self.salvage_plan is None:
                    raise ArchiveError("its side journal is intact: there is nothing to salvage; use "
                                       "`labrig resume` or `labrig verify`", path=str(path))
            elif writable and self.fd is None:
                self._start_journal()
        except BaseException:
            self._release()
            raise
        return self, state

    def _replay(self, state: SessionState, absorbed: str) -> None:
        """Replay the side journal over the file's state; a damaged, cut or missing journal goes to
        :meth:`_damaged` (labrig.archive.salvage), which recovers the committed parts from their own records."""
        path = str(self.path)
        if self.writable and self.journal.exists():
            self.fd = os.open(self.journal, os.O_RDWR | os.O_APPEND)
            try:
                _lock(self.fd)
            except OSError:
                os.close(self.fd)
                self.fd = None
                raise ArchiveError("another process has this session open for writing; close it first",
                                   path=path) from None
        for p in sorted(self.parts.glob("*.tmp")) if self.parts.is_dir() else []:
            self.notes.append(f"incomplete capture file {p.name} (never committed) "
                              + ("removed" if self.writable else "ignored"))
            if self.writable:
                p.unlink()
        parts = part_files(self.parts)
        if not self.journal.exists():
            if parts:
                return self._damaged(state, b"", "the journal is missing")
            if self.writable:
                self._drop_wal()  # killed while starting the side folder: nothing was committed
            return
        data = self.journal.read_bytes()
        recs, end, bad = read_journal(data)
        head = recs[0] if recs and recs[0].get("op") == "journal" else None
        if head is not None and head.get("journal_id") == absorbed:
            if self.writable:  # already absorbed by the file (killed before the side folder was removed)
                self._drop_wal()
            return
        if head is not None and (head.get("session_uuid") != self.session_uuid
                                 or head.get("generation") != self.generation):
            raise ArchiveError(f"{self.journal} belongs to another session or version of this file; move it "
                               "away to open the file as consolidated", path=path)
        if head is None:
            if bad is None and not parts:  # empty, or its first line torn by a kill: nothing committed
                if self.writable:
                    self._drop_wal()
                return
            why = "the journal is empty" if not data else "journal line 1 (its header) is damaged"
            return self._damaged(state, data, why)
        if bad is not None:
            return self._damaged(state, data, f"journal line {bad + 1} is damaged; "
                                 f"{len(data[end:].splitlines())} line(s) from there on are not trusted")
        # Check the journal against the parts before applying it, so that ``state`` is still the file's
        # when it turns out damaged.
        referenced = {str(r["part"]) for r in recs[1:] if r.get("part")}
        orphans = [p for p in parts if p.name not in referenced]
        seqs = [c.seq for c in state.captures.values()] + [int(r["seq"]) for r in recs[1:]
                                                            if r.get("op") == "capture" and "seq" in r]
        if orphans and not self._interrupted_commit(orphans, 1 + max(seqs, default=0)):
            return self._damaged(state, data, f"{len(orphans)} committed part(s) are not in the "
                                 "journal (it was cut or replaced)")
        missing = sorted(p for p in referenced if not (self.parts / p).exists())
        if missing:
            return self._damaged(state, data, f"committed part(s) {', '.join(missing)} are missing "
                                 "from the side folder (deleted or moved)")
        self.journal_id = str(head["journal_id"])
        for rec in recs[1:]:
            try:
                state.apply(rec)
            except (KeyError, TypeError) as err:
                self.problems.append(Problem(str(self.journal), f"record {rec.get('op')!r} unusable ({err})"))
        self.interrupted = True
        self.n_records = len(recs) - 1
        if end < len(data):
            self.notes.append(f"dropped a torn journal line ({len(data) - end} bytes) left by the kill")
            if self.writable:
                os.truncate(self.journal, end)
        for p in orphans:  # the one part whose journal line the kill prevented
            self.notes.append(f"capture file {p.name} was written but never committed (killed before its "
                              "journal line); " + ("removed" if self.writable else "ignored"))
            if self.writable:
                p.unlink()

    def _interrupted_commit(self, orphans: list[Path], next_seq: int) -> bool:
        """True when the parts the journal does not name are what one kill leaves: a single part, written
        and renamed, whose journal line never came (a capture then has the next sequence number)."""
        if len(orphans) != 1:
            return False
        info = read_part(orphans[0])
        if info.record is None:
            return True  # a part of an older labrig: the one leftover a kill can leave
        return info.record.get("op") == "analysis" or info.record.get("seq") == next_seq

    def _damaged(self, state: SessionState, data: bytes, reason: str) -> None:
        """The journal cannot be trusted: rebuild the state from the file, the journal lines that still
        check and the parts' own records (labrig.archive.salvage). Read-only, the rebuilt state is shown with the
        damage as a problem; for writing, only :meth:`open` with ``salvage=True`` proceeds."""
        recs, bad_lines, header_ok = journal_lines(data)
        head = recs[0] if header_ok else None
        if head is not None:
            self.journal_id = str(head["journal_id"])
        infos = [read_part(p) for p in part_files(self.parts)]
        plan = SalvagePlan(reason, lost_lines=bad_lines)
        mine: list[PartInfo] = []
        for info in infos:
            own = info.owner or {}
            if info.problem is None and own.get("session_uuid") == self.session_uuid and \
                    isinstance(own.get("generation"), int) and own["generation"] < self.generation:
                continue  # absorbed by an earlier consolidation: already in the file
            if info.problem is None and (own.get("session_uuid") != self.session_uuid
                                         or own.get("generation") != self.generation
                                         or (head is not None and own.get("journal_id") != head["journal_id"])):
                info.problem = "belongs to another session or version of this file"
            if info.problem is not None:
                plan.unusable.append(f"{info.file}: {info.problem}")
            else:
                mine.append(info)
        trusted = [r for r in recs if r.get("op") != "journal"] if (head is not None or mine) else []
        if not mine and not plan.unusable and (head is None or not trusted):
            self.notes.append(f"{reason}, but it committed nothing that is not in the file; "
                              + ("the side folder was removed" if self.writable else "it is ignored"))
            if self.writable:
                self._drop_wal()
            return

        def energy(st: SessionState) -> float:
            return sum(laser_mj(self.read_per_frame(m)) for m in st.captures.values())

        rebuild(state, trusted, mine, plan, energy, {p.name for p in part_files(self.parts)})
        self.salvage_plan = plan
        self.interrupted = True
        if self.writable and not self.salvaging:
            raise ArchiveError(f"{reason}; nothing was changed. {plan.summary()}. Run `labrig salvage "
                               f"{self.path}` to fold what is intact into the file (the side folder is kept "
                               "beside it), then `labrig resume`", path=str(self.path))
        if not self.writable:
            self.problems.append(Problem(str(self.journal), f"{reason}; shown as `labrig salvage` would rebuild "
                                         f"it: {plan.summary()}"))

    def _start_journal(self) -> None:
        self.parts.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(self.journal, os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC, 0o644)
        _lock(self.fd)
        self.journal_id = uuid.uuid4().hex
        self._write_line({"op": "journal", "journal_id": self.journal_id, "session_uuid": self.session_uuid,
                          "generation": self.generation, "created": utc_now(), "labrig_version": __version__})
        if self.durable:
            fsync_path(self.wal)

    def _drop_wal(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        shutil.rmtree(self.wal, ignore_errors=True)

    def _write_line(self, rec: dict[str, Any]) -> None:
        assert self.fd is not None
        buf = memoryview(journal_line(rec))
        while buf:
            buf = buf[os.write(self.fd, buf):]
        if self.durable:
            os.fsync(self.fd)

    def owner(self) -> dict[str, Any]:
        """What a part records of the session it belongs to (see labrig.archive.salvage)."""
        return {"session_uuid": self.session_uuid, "generation": self.generation, "journal_id": self.journal_id}

    # -- the store interface used by Session ---------------------------------------------------------------
    def append(self, rec: dict[str, Any]) -> None:
        self._write_line(rec)
        self.n_records += 1

    def write_capture(self, meta: CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray],
                      context: list[dict[str, Any]] | None = None) -> tuple[str | None, str]:
        """Write a capture's part; ``context`` holds the records it depends on (its sample's), stored in the
        part so that it can be recovered without the journal."""
        raw = self.live_compression == "none"
        part = meta.name + (RAW_SUFFIX if raw else ".h5")
        tmp = self.parts / (part + ".tmp")
        try:
            if raw:
                sha = write_raw_part(tmp, frames, per_frame, workers=self.workers,
                                      checksum=self.checksum == "capture", durable=self.durable, meta=meta,
                                      owner=self.owner(), part=part, context=context)
            else:
                with h5py.File(tmp, "w", libver=h5meta.LIBVER) as f:
                    sha = write_capture_group(f.create_group("capture"), meta, frames, per_frame,
                                              compression=self.live_compression, workers=self.workers,
                                              checksum=self.checksum == "capture")
                    describe_part(f, capture_record(meta, sha, part), self.owner(), context)
            # the journal line that commits the part is fsynced after it; the raw writer synced its file
            replace_atomically(tmp, self.parts / part, durable=self.durable, synced=raw, sync_folder=False)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return sha, part

    def write_analysis(self, meta: AnalysisMeta, arrays: dict[str, np.ndarray]) -> str:
        part = f"analysis-{uuid.uuid4().hex[:12]}.h5"
        tmp = self.parts / (part + ".tmp")
        try:
            with h5py.File(tmp, "w", libver=h5meta.LIBVER) as f:
                write_analysis_group(f.create_group("analysis"), meta, arrays)
                describe_part(f, {"op": "analysis", **(meta.__dict__ | {"part": part})}, self.owner())
            replace_atomically(tmp, self.parts / part, durable=self.durable, sync_folder=False)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return part

    def _part(self, part: str) -> Path:
        """A committed part file; a clear error when it is gone."""
        p = self.parts / part
        if not p.exists():
            raise ArchiveError(f"the committed part {p} is missing (deleted or moved); put it back, or run "
                               "labrig salvage to keep the rest", path=str(self.path))
        return p

    @contextlib.contextmanager
    def _reading(self, where: str) -> Any:
        """Damaged storage (h5py's OSError, RuntimeError, KeyError, ... or a short raw part) as an ArchiveError
        naming the object."""
        try:
            yield
        except ArchiveError:
            raise
        except Exception as err:  # of many kinds, see above
            raise ArchiveError(f"{where} cannot be read ({type(err).__name__}: {err}); the file is damaged: run "
                               "labrig verify", path=str(self.path)) from None

    @contextlib.contextmanager
    def _group_of(self, part: str | None, inside: str, main: str) -> Any:
        with self._reading("/" + main if part is None else f"{self.parts / part}:/{inside}"):
            if part is None:
                yield self.base[main]
                return
            with h5py.File(self._part(part), "r") as f:
                yield f[inside]

    def _raw(self, meta: CaptureMeta) -> Path | None:
        return self._part(meta.part) if meta.part is not None and meta.part.endswith(RAW_SUFFIX) else None

    def read_frames(self, meta: CaptureMeta, index: int | None) -> np.ndarray:
        if (raw := self._raw(meta)) is not None:
            with self._reading(str(raw)):
                return read_raw_frames(raw, index)
        with self._group_of(meta.part, "capture", f"session/captures/{meta.name}") as g:
            d = g["frames"]
            return np.asarray(d[()] if index is None else d[index])

    def read_frame_digests(self, meta: CaptureMeta) -> list[str] | None:
        if (raw := self._raw(meta)) is not None:
            digests = read_raw_trailer(raw)[0]["frame_digests"]
            return None if digests is None else [str(x) for x in digests]
        with self._group_of(meta.part, "capture", f"session/captures/{meta.name}") as g:
            if "frames_xxh3" not in g:
                return None
            return [x.decode() for x in g["frames_xxh3"][()]]

    def read_per_frame(self, meta: CaptureMeta) -> dict[str, np.ndarray]:
        if (raw := self._raw(meta)) is not None:
            return decode_per_frame(read_raw_trailer(raw)[0]["per_frame"])
        with self._group_of(meta.part, "capture", f"session/captures/{meta.name}") as g:
            return read_per_frame_group(g)

    def read_analysis(self, meta: AnalysisMeta) -> dict[str, np.ndarray]:
        with self._group_of(meta.part, "analysis", f"analysis/{meta.path}") as g:
            return read_analysis_arrays(g)

    def structure_problems(self) -> list[Problem]:
        out = list(self.problems) + h5meta.check(self.base)
        for name, nx in (("/", "NXroot"), ("/session", "NXentry"), ("/session/captures", "NXcollection"),
                         ("/session/instrument", "NXinstrument")):
            try:
                if name in self.base and from_h5(self.base[name].attrs.get("NX_class", "")) != nx:
                    out.append(Problem(name, f"NX_class should be {nx}"))
            except Exception:  # damaged metadata, already reported by h5meta.check
                continue
        return out

    # -- closing -----------------------------------------------------------------------------------------
    def _release(self) -> None:
        if self.base is not None:
            self.base.close()
            self.base = None
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def close(self, state: SessionState, *, consolidate: bool) -> None:
        try:
            if consolidate and (self.fd is not None or self.salvaging):
                self._consolidate(state)
        finally:
            self._release()

    def _rewrite(self, caps: Any, m: CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray]) -> None:
        """Write a committed part's capture into the consolidated file with its compression, checking it
        against the checksum it was committed with (or hashing it now, for checksum="close")."""
        sha = write_capture_group(caps.create_group(m.name), m, frames, per_frame, compression=self.compression,
                                  workers=self.workers)
        if m.checksum is None:
            m.checksum = sha  # checksum="close": hashed now, from the committed part
            caps[m.name].attrs["xxh3"] = sha
        elif sha != m.checksum:
            raise ArchiveError(f"capture {m.part} no longer matches its checksum; nothing was changed, run "
                               "labrig verify", path=str(self.path), where=m.name)

    def _consolidate(self, state: SessionState) -> None:
        """Fold the side folder into a copy of the file and put the copy in its place (atomic rename)."""
        if self.n_records == 0 and not self.salvaging:
            self._drop_wal()
            return
        self.base.close()
        self.base = None
        tmp = self.path.with_name(self.path.name + ".consolidating.tmp")
        shutil.copyfile(self.path, tmp)
        try:
            with h5py.File(tmp, "a", libver=h5meta.LIBVER) as f:
                keep = self._unchanged(f, state)
                write_header(f, state, keep)
                caps = f["session/captures"]
                for m in sorted(state.captures.values(), key=lambda c: c.seq):
                    if m.part is not None:
                        if m.name in caps:
                            del caps[m.name]
                        if self._raw(m) is not None:
                            self._rewrite(caps, m, self.read_frames(m, None), self.read_per_frame(m))
                        else:
                            with h5py.File(self._part(m.part), "r") as pf:
                                src = pf["capture"]
                                if compression_of(src["frames"]) == self.compression and m.checksum is not None:
                                    pf.copy(src, caps, name=m.name)
                                else:
                                    self._rewrite(caps, m, src["frames"][()], read_per_frame_group(src))
                    caps[m.name].attrs["superseded"] = np.bool_(m.superseded)
                for a in state.analyses.values():
                    if a.part is None:
                        continue
                    *up, last = a.path.split("/")
                    g = f["analysis"]
                    for seg in up:
                        g = g.require_group(seg)
                        if "NX_class" not in g.attrs:
                            g.attrs["NX_class"] = "NXcollection"
                    with h5py.File(self._part(a.part), "r") as pf:
                        old = g.get(last)
                        if self.salvaging or (old is not None and any(isinstance(v, h5py.Group)
                                                                      for v in old.values())):
                            # (analyses stored below it stay: rewritten in place; a salvage rewrites from the
                            # records it checked)
                            g = g.require_group(last)
                            if "NX_class" not in g.attrs:
                                g.attrs["NX_class"] = "NXcollection"
                            write_analysis_group(g, a, read_analysis_arrays(pf["analysis"]))
                        else:
                            # the part's group is what write_analysis_group wrote from the same record: copied
                            # whole, its datasets and ~100 attributes in one HDF5 object copy
                            if old is not None:
                                del g[last]
                            pf.copy(pf["analysis"], g, name=last)
                f.attrs["generation"] = np.int64(self.generation + 1)
                f.attrs["absorbed_journal"] = self.journal_id or f"salvaged-{uuid.uuid4().hex}"
                f.attrs["updated_by"] = __version__
                h5meta.stamp(f, keep)
            if self.salvaging:
                self._check_consolidated(tmp, state)
            replace_atomically(tmp, self.path, durable=self.durable)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        if self.salvaging:  # nothing is deleted: the damaged side folder is set aside, named in the report
            if self.fd is not None:
                os.close(self.fd)
                self.fd = None
            stamp = utc_now().replace(":", "").replace("-", "")[:15]
            self.kept_wal = self.wal.with_name(f"{self.wal.name}-salvaged-{stamp}")
            os.replace(self.wal, self.kept_wal)
            return
        self._drop_wal()

    def _unchanged(self, f: Any, state: SessionState) -> list[str]:
        """Subtrees of the file being consolidated (opened, before any change) that this consolidation leaves as
        they are and whose metadata digests stand: stored captures whose part was folded in before and whose
        ``superseded`` flag holds, stored analyses not replaced with nothing new below them, the header's sections
        (steps, instruments, samples, calibrations, provenance) whose state is as the file held it
        (``header_as_stored``; write_header leaves them). None unless the file carries digests (h5meta.stamp) and
        this is not a salvage (which restamps everything it checked)."""
        if self.salvaging or "meta_digests" not in f.attrs:
            return []
        out: list[str] = []
        if self.header_as_stored is not None:
            now = header_sections(state)
            for name, was in self.header_as_stored.items():
                g = f.get(f"session/{name}")
                if name in now and now[name] == was and isinstance(g, h5py.Group) and h5meta.DIGEST_ATTR in g.attrs:
                    out.append(f"/session/{name}")
        caps = f.get("session/captures")
        for m in state.captures.values():
            if m.part is None and caps is not None and m.name in caps:
                g = caps[m.name]
                if h5meta.DIGEST_ATTR in g.attrs and bool(g.attrs.get("superseded", False)) == bool(m.superseded):
                    out.append(f"/session/captures/{m.name}")
        new = [a.path for a in state.analyses.values() if a.part is not None]
        for a in state.analyses.values():
            if a.part is None and f"analysis/{a.path}" in f and not any(p.startswith(a.path + "/") for p in new):
                if h5meta.DIGEST_ATTR in f[f"analysis/{a.path}"].attrs:
                    out.append(f"/analysis/{a.path}")
        return out

    def _check_consolidated(self, tmp: Path, state: SessionState) -> None:
        """Read the consolidated copy back: every capture's frames and per-frame data, every analysis's
        arrays against their checksums (a salvage removes nothing until this holds)."""
        with h5py.File(tmp, "r") as f:
            st, problems = load_file(f, str(tmp))
            for m in state.captures.values():
                g = f.get(f"session/captures/{m.name}")
                if g is None:
                    problems.append(Problem(m.name, "missing from the consolidated file"))
                    continue
                if m.checksum and frames_checksum(np.asarray(g["frames"][()])) != m.checksum:
                    problems.append(Problem(m.name, "frames differ from their checksum"))
                pf = read_per_frame_group(g)
                if any(array_checksum(v) != m.per_frame_checksum.get(k) for k, v in pf.items()):
                    problems.append(Problem(m.name, "per-frame data differ from their checksums"))
            for a in state.analyses.values():
                arrays = read_analysis_arrays(f[f"analysis/{a.path}"])
                if any(array_checksum(v) != a.arrays_checksum.get(k) for k, v in arrays.items()):
                    problems.append(Problem(a.path, "arrays differ from their checksums"))
        if problems:
            raise ArchiveError("the salvaged copy did not check out (" + "; ".join(map(str, problems[:5]))
                               + "); nothing was changed", path=str(self.path))
