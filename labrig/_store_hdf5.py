"""HDF5 store behind :func:`labrig.session.create_session` and :func:`labrig.session.open_session`.

On disk a session is ``SESSION.h5`` (the consolidated file, only ever replaced whole by ``rename``) and,
while it is open for writing or after a kill, a side folder ``SESSION.h5.wal/``::

    SESSION.h5.wal/journal.jsonl      one JSON record per line, "<json>\\t<crc32 hex>\\n"; line 1 names the
                                      journal, the session and the generation of SESSION.h5 it extends
    SESSION.h5.wal/parts/<name>.frames  one finished capture, uncompressed (live_compression "none"): the
                                      frames' raw bytes (uint16 little-endian, C order) then a JSON trailer
                                      (shape, per-frame metadata, frame digests), its length and a magic; it
                                      is written with one ``tofile`` so committing costs what numpy's write does
    SESSION.h5.wal/parts/<name>.h5    one finished capture with live compression, or an analysis
    (each part is written as <part>.tmp and renamed when complete; it counts once the journal names it)

Each part also describes itself: the journal record that commits it, the session it belongs to (uuid,
generation, journal id) and the records it depends on (its sample's), in the raw trailer or as root
attributes ``labrig_record``, ``labrig_owner``, ``labrig_context`` of an ``.h5`` part. A damaged, cut or
missing journal then loses no committed capture: opening to write refuses and names ``labrig salvage``,
which rebuilds the session from the parts (labrig._salvage). A healthy journal with one part it does not
name is what a kill between the part's rename and its journal line leaves; that part is dropped.

Layout of SESSION.h5 (NeXus classes in ``NX_class`` attributes)::

    /                          NXroot: format_version, labrig_version, created, session_uuid, generation,
                               absorbed_journal, updated
    /session                   NXentry: protocol, operator, status, status_reason, rig (TOML), protocol_text,
                               protocol_sha256, sim_config, seed, extra_json, created
    /session/provenance        NXcollection: labrig_version, created, operator, protocol, ... (attrs)
    /session/steps             NXcollection: order; /<step id>: status, reason, started, finished, attempts
    /session/instrument/<dev>  NXinstrument / NXcollection: the device identity
    /session/samples/<id>      NXsample: kind and the sample's attributes
    /session/calibrations/<c>  NXcollection: the calibration's values
    /session/captures/<name>   NXdata (signal "frames"): frames (n, H, W[, 3]) uint16, one frame per chunk,
                               lossless filters; per_frame/<key> (n,), each with its xxh3; attrs kind, seq,
                               sample, step, xxh3, n_frames, frame_shape, created, attempt, superseded, and
                               the capture's own attributes; frames_xxh3 (n,): each frame's XXH3-128
    /analysis/<path>           NXprocess: arrays (each with xxh3), attrs sources, fingerprint, created, ...
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import shutil
import struct
import uuid
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from isal import isal_zlib

from labrig import __version__, _h5meta
from labrig._records import (
    ANALYSIS_SYSTEM_ATTRS,
    CAPTURE_SYSTEM_ATTRS,
    FORMAT_VERSION,
    META_DIGEST_ATTR,
    Problem,
    StepRecord,
    _AnalysisMeta,
    _CaptureMeta,
    _frame_digest,
    _now,
    _State,
    array_checksum,
    combine_digests,
    frames_checksum,
)
from labrig._salvage import PartInfo, SalvagePlan, journal_lines, laser_mj, part_files, read_part, rebuild
from labrig.errors import ArchiveError

_META = frozenset({"NX_class", META_DIGEST_ATTR})  # structural attributes, not values a user set
_PARALLEL_MIN_BYTES = 1 << 20  # compress in threads only frames at least this large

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
        _fsync_path(tmp)
    os.replace(tmp, dest)
    if durable and sync_folder:
        _fsync_path(dest.parent)


def _fsync_path(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _to_h5(v: Any) -> Any:
    """A normalised attribute value (see labrig.session._norm_value) as h5py stores it."""
    if isinstance(v, list):
        if not v:
            return np.array([], dtype=np.float64)
        if isinstance(v[0], str):
            return _h5meta.fixed_string(v)[0]
        if isinstance(v[0], bool):
            return np.array(v, dtype=bool)
        if all(isinstance(x, int) for x in v):
            return np.array(v, dtype=np.int64)
        return np.array(v, dtype=np.float64)
    if isinstance(v, bool):
        return np.bool_(v)
    if isinstance(v, int):
        return np.int64(v)
    if isinstance(v, float):
        return np.float64(v)
    if isinstance(v, str):
        return _h5meta.fixed_string(v)[0]  # fixed-length UTF-8: no global heap (see labrig._h5meta)
    return v


def _py(v: Any) -> Any:
    """An attribute value read by h5py, back as the Python value it was written from."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return [_py(x) for x in v.ravel().tolist()] if v.dtype.kind in "OS" else v.ravel().tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _none(v: Any) -> Any:
    return None if v == "" else v


# NeXus names are letters, digits and "_" (punx: [A-Za-z_][A-Za-z0-9_]*): the archive's flattened keys
# ("extra.address") are written as "extra__address" and read back with the dot; files written before keep
# their dotted names and read the same.
_DOT_ON_DISK = "__"


def _disk_name(k: str) -> str:
    return k.replace(".", _DOT_ON_DISK)


def _api_name(k: str) -> str:
    return k.replace(_DOT_ON_DISK, ".")


def _set_attrs(obj: Any, attrs: dict[str, Any]) -> None:
    for k, v in attrs.items():
        if v is not None:
            obj.attrs[_disk_name(k)] = _to_h5(v)


#: NeXus base class of a device group, by driver (the others stay NXcollection).
_NX_OF_DRIVER = {"elliptec": "NXpositioner", "obis": "NXsource", "cld101x": "NXsource", "opencv": "NXdetector",
                 "rawfolder": "NXdetector", "sim-camera": "NXdetector"}


def _group(parent: Any, name: str, nx_class: str) -> Any:
    g = parent.require_group(name)
    g.attrs["NX_class"] = nx_class
    return g


def _write_per_frame(g: Any, per_frame: dict[str, np.ndarray], sha: dict[str, str]) -> None:
    pg = _group(g, "per_frame", "NXcollection")
    for k, a in per_frame.items():
        if a.dtype.kind == "U":
            data, dt = _h5meta.fixed_string(a.tolist())  # fixed-length: no global heap (see labrig._h5meta)
            d = pg.create_dataset(k, data=data, dtype=dt)
        else:
            d = pg.create_dataset(k, data=a)
        d.attrs["xxh3"] = sha[k]


def _read_per_frame(g: Any) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    pg = g.get("per_frame")
    if pg is None:
        return out
    for k, d in pg.items():
        if h5py.check_string_dtype(d.dtype) is not None:
            out[k] = np.array(d.asstr()[()].tolist(), dtype=str)
        else:
            out[k] = np.asarray(d[()])
    return out


def _deflate(frame: np.ndarray) -> bytes:
    """One chunk through HDF5's shuffle then deflate filters (level 1): the bytes of each element are
    regrouped by significance (HDF5 H5Z shuffle), then compressed into a zlib stream, which HDF5's deflate
    filter (inflate) reads back. ISA-L's deflate writes the same format as zlib's compress2 about ten times
    faster here at the same ratio (770 against 70 MB/s on one core, 1.86x against 1.84x on 12-bit frames)."""
    shuffled = np.ascontiguousarray(frame.reshape(-1).view(np.uint8).reshape(-1, 2).T)
    return isal_zlib.compress(shuffled.data, 1)


_RAW_MAGIC = b"labrig-frames-v1"  # the last 16 bytes of a raw capture part, after the trailer's length
_RAW_SUFFIX = ".frames"


def _encode_per_frame(per_frame: dict[str, np.ndarray]) -> dict[str, list[Any]]:
    """Per-frame arrays as JSON: [dtype, base64 of the little-endian bytes], or ["U", [strings]]."""
    out: dict[str, list[Any]] = {}
    for k, a in per_frame.items():
        if a.dtype.kind == "U":
            out[k] = ["U", [str(x) for x in a.tolist()]]
        else:
            le = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
            out[k] = [le.dtype.str, base64.b64encode(le.tobytes()).decode()]
    return out


def _decode_per_frame(enc: dict[str, list[Any]]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for k, (dt, data) in enc.items():
        if dt == "U":
            out[k] = np.array(data, dtype=str)
        else:
            out[k] = np.frombuffer(base64.b64decode(data), dtype=np.dtype(dt)).astype(np.dtype(dt).newbyteorder("="))
    return out


def capture_record(meta: _CaptureMeta, checksum: str | None, part: str) -> dict[str, Any]:
    """The journal record that commits a capture (also stored in its part, which so describes itself)."""
    return {"op": "capture", **(meta.__dict__ | {"checksum": checksum, "part": part})}


def _write_raw_part(path: Path, frames: np.ndarray, per_frame: dict[str, np.ndarray], *, workers: int,
                    checksum: bool, durable: bool, meta: _CaptureMeta | None = None,
                    owner: dict[str, Any] | None = None, part: str = "",
                    context: list[dict[str, Any]] | None = None) -> str | None:
    """Write one uncompressed capture part (see the module docstring); returns the capture's checksum, or
    None when ``checksum`` is False. The frame digests are computed in threads while the frames are written
    (the write releases the GIL; the hash, 0.04 s/GB, holds it only briefly per frame). With ``meta`` and
    ``owner`` the trailer also holds the capture's journal record and the session it belongs to, so that the
    part can be recovered without the journal (labrig.salvage)."""
    frames = np.ascontiguousarray(frames, dtype="<u2")
    with ThreadPoolExecutor(max_workers=workers) as ex:
        futures = [ex.submit(_frame_digest, frames[i]) for i in range(frames.shape[0])] if checksum else []
        with open(path, "wb") as fh:
            frames.tofile(fh)
            dig = [f.result() for f in futures]
            sha = combine_digests(dig) if checksum else None
            desc: dict[str, Any] = {"shape": list(frames.shape), "dtype": "<u2",
                                    "per_frame": _encode_per_frame(per_frame),
                                    "frame_digests": [d.hex() for d in dig] if checksum else None}
            if meta is not None:
                desc |= {"record": capture_record(meta, sha, part), "owner": owner, "context": context or []}
            trailer = json.dumps(desc, separators=(",", ":"), allow_nan=False).encode()
            fh.write(trailer + struct.pack("<Q", len(trailer)) + _RAW_MAGIC)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
    return sha


def _read_raw_trailer(path: Path) -> tuple[dict[str, Any], int]:
    """(trailer, bytes of frames) of a raw capture part; ArchiveError when it is not whole."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        if size >= 24:
            fh.seek(size - 24)
            tail = fh.read(24)
            if tail[8:] == _RAW_MAGIC:
                (n,) = struct.unpack("<Q", tail[:8])
                if n <= size - 24:
                    fh.seek(size - 24 - n)
                    try:
                        trailer = json.loads(fh.read(n))
                        nbytes = 2 * math.prod(trailer["shape"])
                    except (ValueError, KeyError, TypeError):
                        trailer, nbytes = None, -1
                    if trailer is not None and nbytes == size - 24 - n:
                        return trailer, nbytes
    raise ArchiveError("is not a whole raw capture part (trailer missing or damaged); run labrig verify",
                       path=str(path))


def _read_raw_frames(path: Path, index: int | None) -> np.ndarray:
    trailer, _ = _read_raw_trailer(path)
    shape = tuple(trailer["shape"])
    if index is None:
        return np.fromfile(path, dtype="<u2", count=math.prod(shape)).reshape(shape)
    one = math.prod(shape[1:])
    return np.fromfile(path, dtype="<u2", count=one, offset=2 * one * index).reshape(shape[1:])


# ------------------------------------------------------------------------------------------------------
# writing a capture or an analysis group


def write_capture_group(g: Any, meta: _CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray],
                        *, compression: str, workers: int, checksum: bool = True) -> str | None:
    """Write one capture into group ``g``; returns its checksum (see labrig.session.frames_checksum), or None
    when ``checksum`` is False (the frames are then not hashed)."""
    frames = np.ascontiguousarray(frames, dtype="<u2")
    n, fshape = frames.shape[0], frames.shape[1:]
    kw: dict[str, Any] = {}
    if compression == "gzip":
        kw = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
    elif compression == "lzf":
        kw = {"compression": "lzf", "shuffle": True}
    elif compression == "scaleoffset":
        kw = {"scaleoffset": 0}
    d = g.create_dataset("frames", shape=frames.shape, dtype="<u2", chunks=(1, *fshape), **kw)
    d.attrs["units"] = "counts"
    zero = (0,) * len(fshape)
    with ThreadPoolExecutor(max_workers=workers) as ex:
        # per-frame digests in the pool while this thread writes (the deflate and the write release the GIL)
        digests = [ex.submit(_frame_digest, frames[i]) for i in range(n)] if checksum else []
        if compression == "gzip" and workers > 1 and n > 1 and frames[0].nbytes >= _PARALLEL_MIN_BYTES:
            pending: deque[Any] = deque()
            for i in range(n):
                pending.append(ex.submit(_deflate, frames[i]))
                if len(pending) >= 2 * workers:
                    j = i - len(pending) + 1
                    d.id.write_direct_chunk((j, *zero), pending.popleft().result())
            while pending:
                j = n - len(pending)
                d.id.write_direct_chunk((j, *zero), pending.popleft().result())
        elif compression in ("gzip", "none"):
            for i in range(n):
                d.id.write_direct_chunk((i, *zero), _deflate(frames[i]) if compression == "gzip" else frames[i])
        else:
            for i in range(n):
                d[i] = frames[i]
        dig = [f.result() for f in digests]
    sha = combine_digests(dig) if checksum else None
    if checksum:
        g.create_dataset("frames_xxh3", data=np.array([x.hex() for x in dig], dtype="S32"))
    _write_per_frame(g, per_frame, meta.per_frame_checksum)
    g.attrs["NX_class"] = "NXdata"
    g.attrs["signal"] = "frames"
    _set_attrs(g, meta.attrs)
    _set_attrs(g, {"kind": meta.kind, "seq": meta.seq, "sample": meta.sample or "", "step": meta.step,
                   "n_frames": meta.n_frames, "frame_shape": list(meta.frame_shape), "created": meta.created,
                   "attempt": meta.attempt, "superseded": meta.superseded, "xxh3": sha or ""})
    return sha


def _describe_part(f: Any, record: dict[str, Any], owner: dict[str, Any],
                   context: list[dict[str, Any]] | None = None) -> None:
    """Make an HDF5 part self-describing: the journal record that commits it, the session it belongs to and
    the records it depends on, as JSON attributes of its root (read back by labrig._salvage.read_part)."""
    f.attrs["labrig_record"] = json.dumps(record, separators=(",", ":"), allow_nan=False)
    f.attrs["labrig_owner"] = json.dumps(owner, separators=(",", ":"))
    f.attrs["labrig_context"] = json.dumps(context or [], separators=(",", ":"), allow_nan=False)


def compression_of(d: Any) -> str:
    """The labrig name of a frames dataset's filter ("gzip", "lzf", "scaleoffset" or "none")."""
    if d.compression in ("gzip", "lzf"):
        return str(d.compression)
    return "scaleoffset" if d.scaleoffset is not None else "none"


def read_capture_meta(g: Any, name: str) -> _CaptureMeta:
    a = g.attrs
    pf_sha = {k: str(_py(d.attrs.get("xxh3", ""))) for k, d in g.get("per_frame", {}).items()}
    user = {_api_name(k): _py(v) for k, v in a.items() if k not in CAPTURE_SYSTEM_ATTRS}
    return _CaptureMeta(name=name, seq=int(a["seq"]), kind=str(_py(a["kind"])), sample=_none(_py(a["sample"])),
                        step=str(_py(a["step"])), attrs=user, checksum=str(_py(a["xxh3"])) or None,
                        n_frames=int(a["n_frames"]), frame_shape=[int(x) for x in _py(a["frame_shape"])],
                        per_frame_checksum=pf_sha, created=str(_py(a.get("created", ""))),
                        attempt=int(a.get("attempt", 1)), superseded=bool(a.get("superseded", False)), part=None)


def write_analysis_group(g: Any, meta: _AnalysisMeta, arrays: dict[str, np.ndarray]) -> None:
    for k in [k for k, v in g.items() if isinstance(v, h5py.Dataset)]:
        del g[k]
    for k in list(g.attrs):
        del g.attrs[k]
    for k, a in arrays.items():
        kw: dict[str, Any] = {}
        if a.ndim and a.size > 4096:
            kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
        d = g.create_dataset(k, data=a, **kw)
        d.attrs["xxh3"] = meta.arrays_checksum[k]
    g.attrs["NX_class"] = "NXprocess"
    _set_attrs(g, meta.attrs)
    _set_attrs(g, {"sources": list(meta.sources), "fingerprint": meta.fingerprint, "created": meta.created,
                   "arrays": list(arrays)})
    if not meta.sources:
        g.attrs["sources"] = np.array([], dtype=h5py.string_dtype())
    if not arrays:
        g.attrs["arrays"] = np.array([], dtype=h5py.string_dtype())


def read_analysis_arrays(g: Any) -> dict[str, np.ndarray]:
    names = [str(x) for x in _py(g.attrs.get("arrays", []))]
    return {k: np.asarray(g[k][()]) for k in names}


# ------------------------------------------------------------------------------------------------------
# header (everything but captures and analyses), written at creation and at every consolidation


def write_header(f: Any, state: _State) -> None:
    h = state.header
    f.attrs["NX_class"] = "NXroot"
    _set_attrs(f, {"format_version": h["format_version"], "labrig_version": h["labrig_version"],
                   "created": h["created"], "creator": "labrig", "updated": _now()})
    s = _group(f, "session", "NXentry")
    _set_attrs(s, {"protocol": h["protocol"], "operator": h["operator"], "status": state.status,
                   "status_reason": state.status_reason or "", "rig": h["rig_toml"],
                   "protocol_text": h["protocol_text"], "protocol_sha256": h["provenance"]["protocol_sha256"],
                   "created": h["created"], "extra_json": json.dumps(h.get("extra") or {})})
    for k in ("sim_config", "seed"):
        if k in s.attrs:
            del s.attrs[k]
    if h.get("sim_config") is not None:
        s.attrs["sim_config"] = h["sim_config"]
    if h.get("seed") is not None:
        s.attrs["seed"] = np.int64(h["seed"])
    for name in ("provenance", "steps", "instrument", "samples", "calibrations"):
        if name in s:
            del s[name]
    _set_attrs(_group(s, "provenance", "NXcollection"), h["provenance"])
    steps = _group(s, "steps", "NXcollection")
    steps.attrs["order"] = np.array(list(state.steps), dtype=h5py.string_dtype())
    for r in state.steps.values():
        _set_attrs(_group(steps, r.id, "NXcollection"),
                   {"status": r.status, "reason": r.reason or "", "started": r.started or "",
                    "finished": r.finished or "", "attempts": r.attempts})
    ins = _group(s, "instrument", "NXinstrument")
    for name, ident in state.instruments.items():
        _set_attrs(_group(ins, name, _NX_OF_DRIVER.get(str(ident.get("driver", "")), "NXcollection")), ident)
    sam = _group(s, "samples", "NXcollection")
    for sid, attrs in state.samples.items():
        _set_attrs(_group(sam, sid, "NXsample"), attrs)
    cal = _group(s, "calibrations", "NXcollection")
    for name, vals in state.calibrations.items():
        g = cal
        for seg in name.split("/")[:-1]:
            g = g.require_group(seg)
            g.attrs.setdefault("NX_class", "NXcollection")
        _set_attrs(_group(g, name.split("/")[-1], "NXparameters"), vals)
    _group(s, "captures", "NXcollection")
    _group(f, "analysis", "NXcollection")


def load_file(f: Any, where: str) -> tuple[_State, list[Problem]]:
    """Read the consolidated file into a state; damage that still lets the rest be read becomes Problems."""
    problems: list[Problem] = []
    if "format_version" not in f.attrs or "session" not in f:
        raise ArchiveError("not a labrig session (no format_version or /session); check the path", path=where)
    fv = int(f.attrs["format_version"])
    if fv > FORMAT_VERSION:
        raise ArchiveError(f"format_version {fv} is newer than this labrig reads ({FORMAT_VERSION}); upgrade",
                           path=where)
    if fv < FORMAT_VERSION:
        raise ArchiveError(f"format_version {fv} (SHA-256 checksums, labrig 0.1.0) is older than this labrig "
                           f"reads ({FORMAT_VERSION}); read it with `pip install labrig==0.1.0`", path=where)
    s = f["session"]
    sa = s.attrs
    need = ("protocol", "operator", "status", "rig", "protocol_text")
    for k in need:
        if k not in sa:
            problems.append(Problem("/session", f"attribute {k!r} is missing"))
    prov = {_api_name(k): _py(v) for k, v in s["provenance"].attrs.items() if k not in _META} \
        if "provenance" in s else {}
    for k in ("seed",):
        prov.setdefault(k, None)
    try:
        extra = json.loads(str(_py(sa.get("extra_json", "{}"))))
    except ValueError:
        problems.append(Problem("/session", "extra_json is not valid JSON"))
        extra = {}
    header = {"format_version": fv, "labrig_version": str(_py(f.attrs.get("labrig_version", ""))),
              "created": str(_py(f.attrs.get("created", ""))), "protocol": str(_py(sa.get("protocol", ""))),
              "protocol_text": str(_py(sa.get("protocol_text", ""))), "operator": str(_py(sa.get("operator", ""))),
              "rig_toml": str(_py(sa.get("rig", ""))),
              "sim_config": _py(sa["sim_config"]) if "sim_config" in sa else None,
              "seed": int(sa["seed"]) if "seed" in sa else None, "extra": extra, "provenance": prov}
    st = _State(header=header, status=str(_py(sa.get("status", ""))), status_reason=_none(_py(sa.get(
        "status_reason", ""))))
    for name in ("provenance", "steps", "instrument", "samples", "calibrations", "captures"):
        if name not in s:
            problems.append(Problem(f"/session/{name}", "group is missing"))
    if "steps" in s:
        sg = s["steps"]
        for sid in [str(x) for x in _py(sg.attrs.get("order", []))]:
            if sid not in sg:
                problems.append(Problem(f"/session/steps/{sid}", "listed in order but missing"))
                continue
            a = sg[sid].attrs
            st.steps[sid] = StepRecord(sid, str(_py(a.get("status", ""))), _none(_py(a.get("reason", ""))),
                                       _none(_py(a.get("started", ""))), _none(_py(a.get("finished", ""))),
                                       int(a.get("attempts", 0)))
    for gname, target in (("instrument", st.instruments), ("samples", st.samples)):
        for k, g in (s[gname].items() if gname in s else []):
            target[k] = {_api_name(a): _py(v) for a, v in g.attrs.items() if a not in _META}
    if "calibrations" in s:
        def visit_cal(path: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group) and _py(obj.attrs.get("NX_class", "")) == "NXparameters":
                st.calibrations[path] = {_api_name(a): _py(v) for a, v in obj.attrs.items() if a not in _META}
        s["calibrations"].visititems(visit_cal)
    for name, g in (s["captures"].items() if "captures" in s else []):
        where_c = f"/session/captures/{name}"
        try:
            m = read_capture_meta(g, name)
        except (KeyError, ValueError, TypeError) as err:
            problems.append(Problem(where_c, f"attributes are incomplete ({err}); capture skipped"))
            continue
        if "frames" not in g:
            problems.append(Problem(where_c, "no frames dataset"))
        elif g["frames"].chunks is None or g["frames"].chunks[0] != 1:
            problems.append(Problem(f"{where_c}/frames", f"chunks {g['frames'].chunks}, expected one frame each"))
        st.captures[name] = m
    if "analysis" in f:
        def visit(path: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group) and _py(obj.attrs.get("NX_class", "")) == "NXprocess":
                a = obj.attrs
                try:
                    arrays = [str(x) for x in _py(a.get("arrays", []))]
                    st.analyses[path] = _AnalysisMeta(
                        path=path, attrs={_api_name(k): _py(v) for k, v in a.items()
                                          if k not in ANALYSIS_SYSTEM_ATTRS},
                        sources=[str(x) for x in _py(a.get("sources", []))],
                        fingerprint=str(_py(a["fingerprint"])),
                        arrays_checksum={k: str(_py(obj[k].attrs.get("xxh3", ""))) if k in obj else "missing"
                                       for k in arrays},
                        created=str(_py(a.get("created", ""))), part=None)
                except KeyError as err:
                    problems.append(Problem(f"/analysis/{path}", f"incomplete ({err})"))
        f["analysis"].visititems(visit)
    return st, problems


# ------------------------------------------------------------------------------------------------------
# the journal


def _line(rec: dict[str, Any]) -> bytes:
    body = json.dumps(rec, separators=(",", ":"), allow_nan=False).encode()
    return body + b"\t" + f"{zlib.crc32(body):08x}".encode() + b"\n"


def read_journal(data: bytes) -> tuple[list[dict[str, Any]], int, int | None]:
    """Parse journal bytes: (records, end offset of the last good line, index of a damaged line or None).

    A damaged line is one whose CRC or JSON fails; what follows it is not trusted. A last line without its
    newline is the torn tail of a kill and is not counted as damage.
    """
    recs: list[dict[str, Any]] = []
    pos = 0
    idx = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            return recs, pos, None  # torn tail
        raw = data[pos:nl]
        body, _, crc = raw.rpartition(b"\t")
        try:
            ok = crc and int(crc, 16) == zlib.crc32(body)
            rec = json.loads(body) if ok else None
        except ValueError:
            rec = None
        if not isinstance(rec, dict):
            return recs, pos, idx
        recs.append(rec)
        pos = nl + 1
        idx += 1
    return recs, pos, None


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

    # -- creation and opening ---------------------------------------------------------------------------
    @classmethod
    def create(cls, path: Path, state: _State, *, compression: str, live_compression: str, durable: bool,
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
        with h5py.File(tmp, "w", libver=_h5meta.LIBVER) as f:
            write_header(f, state)
            f.attrs["session_uuid"] = self.session_uuid
            f.attrs["generation"] = np.int64(0)
            _h5meta.stamp(f)
        replace_atomically(tmp, path, durable=durable)
        self._start_journal()
        self.base = h5py.File(path, "r")
        return self

    @classmethod
    def open(cls, path: Path, *, writable: bool, compression: str, live_compression: str, durable: bool,
             workers: int | None, checksum: str = "capture", salvage: bool = False) -> tuple[Hdf5Store, _State]:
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
                self.session_uuid = str(_py(self.base.attrs.get("session_uuid", "")))
                self.generation = int(self.base.attrs.get("generation", 0))
                absorbed = str(_py(self.base.attrs.get("absorbed_journal", "")))
            except ArchiveError:
                raise
            except Exception as err:  # damaged metadata surfaces as h5py OSError/RuntimeError/KeyError/...
                where = next((str(p) for p in _h5meta.check(self.base)[:1]), "its metadata")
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

    def _replay(self, state: _State, absorbed: str) -> None:
        """Replay the side journal over the file's state; a damaged, cut or missing journal goes to
        :meth:`_damaged` (labrig._salvage), which recovers the committed parts from their own records."""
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

    def _damaged(self, state: _State, data: bytes, reason: str) -> None:
        """The journal cannot be trusted: rebuild the state from the file, the journal lines that still
        check and the parts' own records (labrig._salvage). Read-only, the rebuilt state is shown with the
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

        def energy(st: _State) -> float:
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
                          "generation": self.generation, "created": _now(), "labrig_version": __version__})
        if self.durable:
            _fsync_path(self.wal)

    def _drop_wal(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
        shutil.rmtree(self.wal, ignore_errors=True)

    def _write_line(self, rec: dict[str, Any]) -> None:
        assert self.fd is not None
        buf = memoryview(_line(rec))
        while buf:
            buf = buf[os.write(self.fd, buf):]
        if self.durable:
            os.fsync(self.fd)

    def owner(self) -> dict[str, Any]:
        """What a part records of the session it belongs to (see labrig._salvage)."""
        return {"session_uuid": self.session_uuid, "generation": self.generation, "journal_id": self.journal_id}

    # -- the store interface used by Session ---------------------------------------------------------------
    def append(self, rec: dict[str, Any]) -> None:
        self._write_line(rec)
        self.n_records += 1

    def write_capture(self, meta: _CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray],
                      context: list[dict[str, Any]] | None = None) -> tuple[str | None, str]:
        """Write a capture's part; ``context`` holds the records it depends on (its sample's), stored in the
        part so that it can be recovered without the journal."""
        raw = self.live_compression == "none"
        part = meta.name + (_RAW_SUFFIX if raw else ".h5")
        tmp = self.parts / (part + ".tmp")
        try:
            if raw:
                sha = _write_raw_part(tmp, frames, per_frame, workers=self.workers,
                                      checksum=self.checksum == "capture", durable=self.durable, meta=meta,
                                      owner=self.owner(), part=part, context=context)
            else:
                with h5py.File(tmp, "w", libver=_h5meta.LIBVER) as f:
                    sha = write_capture_group(f.create_group("capture"), meta, frames, per_frame,
                                              compression=self.live_compression, workers=self.workers,
                                              checksum=self.checksum == "capture")
                    _describe_part(f, capture_record(meta, sha, part), self.owner(), context)
            # the journal line that commits the part is fsynced after it; the raw writer synced its file
            replace_atomically(tmp, self.parts / part, durable=self.durable, synced=raw, sync_folder=False)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return sha, part

    def write_analysis(self, meta: _AnalysisMeta, arrays: dict[str, np.ndarray]) -> str:
        part = f"analysis-{uuid.uuid4().hex[:12]}.h5"
        tmp = self.parts / (part + ".tmp")
        try:
            with h5py.File(tmp, "w", libver=_h5meta.LIBVER) as f:
                write_analysis_group(f.create_group("analysis"), meta, arrays)
                _describe_part(f, {"op": "analysis", **(meta.__dict__ | {"part": part})}, self.owner())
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

    def _raw(self, meta: _CaptureMeta) -> Path | None:
        return self._part(meta.part) if meta.part is not None and meta.part.endswith(_RAW_SUFFIX) else None

    def read_frames(self, meta: _CaptureMeta, index: int | None) -> np.ndarray:
        if (raw := self._raw(meta)) is not None:
            with self._reading(str(raw)):
                return _read_raw_frames(raw, index)
        with self._group_of(meta.part, "capture", f"session/captures/{meta.name}") as g:
            d = g["frames"]
            return np.asarray(d[()] if index is None else d[index])

    def read_frame_digests(self, meta: _CaptureMeta) -> list[str] | None:
        if (raw := self._raw(meta)) is not None:
            digests = _read_raw_trailer(raw)[0]["frame_digests"]
            return None if digests is None else [str(x) for x in digests]
        with self._group_of(meta.part, "capture", f"session/captures/{meta.name}") as g:
            if "frames_xxh3" not in g:
                return None
            return [x.decode() for x in g["frames_xxh3"][()]]

    def read_per_frame(self, meta: _CaptureMeta) -> dict[str, np.ndarray]:
        if (raw := self._raw(meta)) is not None:
            return _decode_per_frame(_read_raw_trailer(raw)[0]["per_frame"])
        with self._group_of(meta.part, "capture", f"session/captures/{meta.name}") as g:
            return _read_per_frame(g)

    def read_analysis(self, meta: _AnalysisMeta) -> dict[str, np.ndarray]:
        with self._group_of(meta.part, "analysis", f"analysis/{meta.path}") as g:
            return read_analysis_arrays(g)

    def structure_problems(self) -> list[Problem]:
        out = list(self.problems) + _h5meta.check(self.base)
        for name, nx in (("/", "NXroot"), ("/session", "NXentry"), ("/session/captures", "NXcollection"),
                         ("/session/instrument", "NXinstrument")):
            try:
                if name in self.base and _py(self.base[name].attrs.get("NX_class", "")) != nx:
                    out.append(Problem(name, f"NX_class should be {nx}"))
            except Exception:  # damaged metadata, already reported by _h5meta.check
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

    def close(self, state: _State, *, consolidate: bool) -> None:
        try:
            if consolidate and (self.fd is not None or self.salvaging):
                self._consolidate(state)
        finally:
            self._release()

    def _rewrite(self, caps: Any, m: _CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray]) -> None:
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

    def _consolidate(self, state: _State) -> None:
        """Fold the side folder into a copy of the file and put the copy in its place (atomic rename)."""
        if self.n_records == 0 and not self.salvaging:
            self._drop_wal()
            return
        self.base.close()
        self.base = None
        tmp = self.path.with_name(self.path.name + ".consolidating.tmp")
        shutil.copyfile(self.path, tmp)
        try:
            with h5py.File(tmp, "a", libver=_h5meta.LIBVER) as f:
                write_header(f, state)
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
                                    self._rewrite(caps, m, src["frames"][()], _read_per_frame(src))
                    caps[m.name].attrs["superseded"] = np.bool_(m.superseded)
                for a in state.analyses.values():
                    if a.part is None:
                        continue
                    g = f["analysis"]
                    for seg in a.path.split("/"):
                        g = g.require_group(seg)
                        if "NX_class" not in g.attrs:
                            g.attrs["NX_class"] = "NXcollection"
                    with h5py.File(self._part(a.part), "r") as pf:
                        write_analysis_group(g, a, read_analysis_arrays(pf["analysis"]))
                f.attrs["generation"] = np.int64(self.generation + 1)
                f.attrs["absorbed_journal"] = self.journal_id or f"salvaged-{uuid.uuid4().hex}"
                f.attrs["updated_by"] = __version__
                _h5meta.stamp(f)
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
            stamp = _now().replace(":", "").replace("-", "")[:15]
            self.kept_wal = self.wal.with_name(f"{self.wal.name}-salvaged-{stamp}")
            os.replace(self.wal, self.kept_wal)
            return
        self._drop_wal()

    def _check_consolidated(self, tmp: Path, state: _State) -> None:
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
                pf = _read_per_frame(g)
                if any(array_checksum(v) != m.per_frame_checksum.get(k) for k, v in pf.items()):
                    problems.append(Problem(m.name, "per-frame data differ from their checksums"))
            for a in state.analyses.values():
                arrays = read_analysis_arrays(f[f"analysis/{a.path}"])
                if any(array_checksum(v) != a.arrays_checksum.get(k) for k, v in arrays.items()):
                    problems.append(Problem(a.path, "arrays differ from their checksums"))
        if problems:
            raise ArchiveError("the salvaged copy did not check out (" + "; ".join(map(str, problems[:5]))
                               + "); nothing was changed", path=str(self.path))
