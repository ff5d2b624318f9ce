"""The layout of a consolidated ``SESSION.h5`` and of the ``.h5`` parts: how the archive's records and arrays
are written to HDF5 groups and attributes, and read back.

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

import json
import pickle
from collections import deque
from collections.abc import Collection
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import h5py
import numpy as np
from isal import isal_zlib

from labrig.archive import h5meta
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
    combine_digests,
    frame_digest,
    utc_now,
)
from labrig.errors import ArchiveError

_META = frozenset({"NX_class", META_DIGEST_ATTR})  # structural attributes, not values a user set
_PARALLEL_MIN_BYTES = 1 << 20  # compress in threads only frames at least this large


def _to_h5(v: Any) -> Any:
    """A normalised attribute value (see labrig.archive.checks.norm_attrs) as h5py stores it."""
    if isinstance(v, list):
        if not v:
            return np.array([], dtype=np.float64)
        if isinstance(v[0], str):
            return h5meta.fixed_string(v)[0]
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
        return h5meta.fixed_string(v)[0]  # fixed-length UTF-8: no global heap (see labrig.archive.h5meta)
    return v


def from_h5(v: Any) -> Any:
    """An attribute value read by h5py, back as the Python value it was written from."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return [from_h5(x) for x in v.ravel().tolist()] if v.dtype.kind in "OS" else v.ravel().tolist()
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
            data, dt = h5meta.fixed_string(a.tolist())  # fixed-length: no global heap (see labrig.archive.h5meta)
            d = pg.create_dataset(k, data=data, dtype=dt)
        else:
            d = pg.create_dataset(k, data=a)
        d.attrs["xxh3"] = sha[k]


def read_per_frame_group(g: Any) -> dict[str, np.ndarray]:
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


def deflate_chunk(frame: np.ndarray) -> bytes:
    """One chunk through HDF5's shuffle then deflate filters (level 1): the bytes of each element are
    regrouped by significance (HDF5 H5Z shuffle), then compressed into a zlib stream, which HDF5's deflate
    filter (inflate) reads back. ISA-L's deflate writes the same format as zlib's compress2, far faster at
    the same ratio (figures in docs/benchmarks.md)."""
    shuffled = np.ascontiguousarray(frame.reshape(-1).view(np.uint8).reshape(-1, 2).T)
    return isal_zlib.compress(shuffled.data, 1)


# ------------------------------------------------------------------------------------------------------
# writing a capture or an analysis group


def write_capture_group(g: Any, meta: CaptureMeta, frames: np.ndarray, per_frame: dict[str, np.ndarray],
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
        digests = [ex.submit(frame_digest, frames[i]) for i in range(n)] if checksum else []
        if compression == "gzip" and workers > 1 and n > 1 and frames[0].nbytes >= _PARALLEL_MIN_BYTES:
            pending: deque[Any] = deque()
            for i in range(n):
                pending.append(ex.submit(deflate_chunk, frames[i]))
                if len(pending) >= 2 * workers:
                    j = i - len(pending) + 1
                    d.id.write_direct_chunk((j, *zero), pending.popleft().result())
            while pending:
                j = n - len(pending)
                d.id.write_direct_chunk((j, *zero), pending.popleft().result())
        elif compression in ("gzip", "none"):
            for i in range(n):
                d.id.write_direct_chunk((i, *zero), deflate_chunk(frames[i]) if compression == "gzip" else frames[i])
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


def describe_part(f: Any, record: dict[str, Any], owner: dict[str, Any],
                   context: list[dict[str, Any]] | None = None) -> None:
    """Make an HDF5 part self-describing: the journal record that commits it, the session it belongs to and
    the records it depends on, as JSON attributes of its root (read back by labrig.archive.salvage.read_part)."""
    f.attrs["labrig_record"] = json.dumps(record, separators=(",", ":"), allow_nan=False)
    f.attrs["labrig_owner"] = json.dumps(owner, separators=(",", ":"))
    f.attrs["labrig_context"] = json.dumps(context or [], separators=(",", ":"), allow_nan=False)


def compression_of(d: Any) -> str:
    """The labrig name of a frames dataset's filter ("gzip", "lzf", "scaleoffset" or "none")."""
    if d.compression in ("gzip", "lzf"):
        return str(d.compression)
    return "scaleoffset" if d.scaleoffset is not None else "none"


def read_capture_meta(g: Any, name: str) -> CaptureMeta:
    a = g.attrs
    pf_sha = {k: str(from_h5(d.attrs.get("xxh3", ""))) for k, d in g.get("per_frame", {}).items()}
    user = {_api_name(k): from_h5(v) for k, v in a.items() if k not in CAPTURE_SYSTEM_ATTRS}
    return CaptureMeta(name=name, seq=int(a["seq"]), kind=str(from_h5(a["kind"])), sample=_none(from_h5(a["sample"])),
                        step=str(from_h5(a["step"])), attrs=user, checksum=str(from_h5(a["xxh3"])) or None,
                        n_frames=int(a["n_frames"]), frame_shape=[int(x) for x in from_h5(a["frame_shape"])],
                        per_frame_checksum=pf_sha, created=str(from_h5(a.get("created", ""))),
                        attempt=int(a.get("attempt", 1)), superseded=bool(a.get("superseded", False)), part=None)


def write_analysis_group(g: Any, meta: AnalysisMeta, arrays: dict[str, np.ndarray]) -> None:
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
    names = [str(x) for x in from_h5(g.attrs.get("arrays", []))]
    return {k: np.asarray(g[k][()]) for k in names}


# ------------------------------------------------------------------------------------------------------
# header (everything but captures and analyses), written at creation and at every consolidation


#: the /session subtrees write_header makes from the state (deleted and written whole, unless kept)
HEADER_SECTIONS = ("provenance", "steps", "instrument", "samples", "calibrations")


def header_sections(state: SessionState) -> dict[str, bytes]:
    """Each of :data:`HEADER_SECTIONS`' state as pickled bytes: equal bytes are the same values of the same types,
    so write_header would write that subtree as it did (unequal bytes may still be equal values: rewritten). A
    section that does not pickle is left out (and so always written)."""
    of = {"provenance": state.header.get("provenance"), "steps": state.steps, "instrument": state.instruments,
          "samples": state.samples, "calibrations": state.calibrations}
    out: dict[str, bytes] = {}
    for name in HEADER_SECTIONS:
        try:
            out[name] = pickle.dumps(of[name], protocol=5)
        except Exception:  # (pickle raises PicklingError, TypeError, AttributeError, ... by what it meets)
            continue
    return out


def write_header(f: Any, state: SessionState, keep: Collection[str] = ()) -> None:
    """The file's and /session's attributes and the :data:`HEADER_SECTIONS` subtrees from ``state``. ``keep``:
    paths ("/session/steps") of sections the file holds as the state has them, left untouched (their digests
    stand; see Hdf5Store._unchanged)."""
    h = state.header
    f.attrs["NX_class"] = "NXroot"
    _set_attrs(f, {"format_version": h["format_version"], "labrig_version": h["labrig_version"],
                   "created": h["created"], "creator": "labrig", "updated": utc_now()})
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
    write = [name for name in HEADER_SECTIONS if f"/session/{name}" not in keep or name not in s]
    for name in write:
        if name in s:
            del s[name]
    if "provenance" in write:
        _set_attrs(_group(s, "provenance", "NXcollection"), h["provenance"])
    if "steps" in write:
        steps = _group(s, "steps", "NXcollection")
        steps.attrs["order"] = np.array(list(state.steps), dtype=h5py.string_dtype())
        for r in state.steps.values():
            _set_attrs(_group(steps, r.id, "NXcollection"),
                       {"status": r.status, "reason": r.reason or "", "started": r.started or "",
                        "finished": r.finished or "", "attempts": r.attempts})
    if "instrument" in write:
        ins = _group(s, "instrument", "NXinstrument")
        for name, ident in state.instruments.items():
            _set_attrs(_group(ins, name, _NX_OF_DRIVER.get(str(ident.get("driver", "")), "NXcollection")), ident)
    if "samples" in write:
        sam = _group(s, "samples", "NXcollection")
        for sid, attrs in state.samples.items():
            _set_attrs(_group(sam, sid, "NXsample"), attrs)
    if "calibrations" in write:
        cal = _group(s, "calibrations", "NXcollection")
        for name, vals in state.calibrations.items():
            g = cal
            for seg in name.split("/")[:-1]:
                g = g.require_group(seg)
                g.attrs.setdefault("NX_class", "NXcollection")
            _set_attrs(_group(g, name.split("/")[-1], "NXparameters"), vals)
    _group(s, "captures", "NXcollection")
    _group(f, "analysis", "NXcollection")


def load_file(f: Any, where: str) -> tuple[SessionState, list[Problem]]:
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
    prov = {_api_name(k): from_h5(v) for k, v in s["provenance"].attrs.items() if k not in _META} \
        if "provenance" in s else {}
    for k in ("seed",):
        prov.setdefault(k, None)
    try:
        extra = json.loads(str(from_h5(sa.get("extra_json", "{}"))))
    except ValueError:
        problems.append(Problem("/session", "extra_json is not valid JSON"))
        extra = {}
    header = {"format_version": fv, "labrig_version": str(from_h5(f.attrs.get("labrig_version", ""))),
              "created": str(from_h5(f.attrs.get("created", ""))), "protocol": str(from_h5(sa.get("protocol", ""))),
              "protocol_text": str(from_h5(sa.get("protocol_text", ""))), "operator": str(from_h5(sa.get("operator", ""))),
              "rig_toml": str(from_h5(sa.get("rig", ""))),
              "sim_config": from_h5(sa["sim_config"]) if "sim_config" in sa else None,
              "seed": int(sa["seed"]) if "seed" in sa else None, "extra": extra, "provenance": prov}
    st = SessionState(header=header, status=str(from_h5(sa.get("status", ""))), status_reason=_none(from_h5(sa.get(
        "status_reason", ""))))
    for name in ("provenance", "steps", "instrument", "samples", "calibrations", "captures"):
        if name not in s:
            problems.append(Problem(f"/session/{name}", "group is missing"))
    if "steps" in s:
        sg = s["steps"]
        for sid in [str(x) for x in from_h5(sg.attrs.get("order", []))]:
            if sid not in sg:
                problems.append(Problem(f"/session/steps/{sid}", "listed in order but missing"))
                continue
            a = sg[sid].attrs
            st.steps[sid] = StepRecord(sid, str(from_h5(a.get("status", ""))), _none(from_h5(a.get("reason", ""))),
                                       _none(from_h5(a.get("started", ""))), _none(from_h5(a.get("finished", ""))),
                                       int(a.get("attempts", 0)))
    for gname, target in (("instrument", st.instruments), ("samples", st.samples)):
        for k, g in (s[gname].items() if gname in s else []):
            target[k] = {_api_name(a): from_h5(v) for a, v in g.attrs.items() if a not in _META}
    if "calibrations" in s:
        def visit_cal(path: str, obj: Any) -> None:
            if isinstance(obj, h5py.Group) and from_h5(obj.attrs.get("NX_class", "")) == "NXparameters":
                st.calibrations[path] = {_api_name(a): from_h5(v) for a, v in obj.attrs.items() if a not in _META}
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
            if isinstance(obj, h5py.Group) and from_h5(obj.attrs.get("NX_class", "")) == "NXprocess":
                a = obj.attrs
                try:
                    arrays = [str(x) for x in from_h5(a.get("arrays", []))]
                    st.analyses[path] = AnalysisMeta(
                        path=path, attrs={_api_name(k): from_h5(v) for k, v in a.items()
                                          if k not in ANALYSIS_SYSTEM_ATTRS},
                        sources=[str(x) for x in from_h5(a.get("sources", []))],
                        fingerprint=str(from_h5(a["fingerprint"])),
                        arrays_checksum={k: str(from_h5(obj[k].attrs.get("xxh3", ""))) if k in obj else "missing"
                                       for k in arrays},
                        created=str(from_h5(a.get("created", ""))), part=None)
                except KeyError as err:
                    problems.append(Problem(f"/analysis/{path}", f"incomplete ({err})"))
        f["analysis"].visititems(visit)
    return st, problems
