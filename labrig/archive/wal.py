"""The formats of the side folder ``SESSION.h5.wal/`` that a session writes to while it is open: the
journal's lines and the uncompressed capture parts::

    SESSION.h5.wal/journal.jsonl      one JSON record per line, "<json>\\t<crc32 hex>\\n"; line 1 names the
                                      journal, the session and the generation of SESSION.h5 it extends
    SESSION.h5.wal/parts/<name>.frames  one finished capture, uncompressed (live_compression "none"): the
                                      frames' raw bytes (uint16 little-endian, C order) then a JSON trailer
                                      (shape, per-frame metadata, frame digests), its length and a magic; it
                                      is written with one ``tofile`` so committing costs what numpy's write does
    SESSION.h5.wal/parts/<name>.h5    one finished capture with live compression, or an analysis
    (each part is written as <part>.tmp and renamed when complete; it counts once the journal names it)

Each part describes itself (see :mod:`labrig.archive.store_hdf5`), so that :mod:`labrig.archive.salvage` can recover it
without the journal.
"""

from __future__ import annotations

import base64
import json
import math
import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from labrig.archive.records import CaptureMeta, combine_digests, frame_digest
from labrig.errors import ArchiveError

_RAW_MAGIC = b"labrig-frames-v1"  # the last 16 bytes of a raw capture part, after the trailer's length
RAW_SUFFIX = ".frames"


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


def decode_per_frame(enc: dict[str, list[Any]]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for k, (dt, data) in enc.items():
        if dt == "U":
            out[k] = np.array(data, dtype=str)
        else:
            out[k] = np.frombuffer(base64.b64decode(data), dtype=np.dtype(dt)).astype(np.dtype(dt).newbyteorder("="))
    return out


def capture_record(meta: CaptureMeta, checksum: str | None, part: str) -> dict[str, Any]:
    """The journal record that commits a capture (also stored in its part, which so describes itself)."""
    return {"op": "capture", **(meta.__dict__ | {"checksum": checksum, "part": part})}


def write_raw_part(path: Path, frames: np.ndarray, per_frame: dict[str, np.ndarray], *, workers: int,
                    checksum: bool, durable: bool, meta: CaptureMeta | None = None,
                    owner: dict[str, Any] | None = None, part: str = "",
                    context: list[dict[str, Any]] | None = None) -> str | None:
    """Write one uncompressed capture part (see the module docstring); returns the capture's checksum, or
    None when ``checksum`` is False. The frame digests are computed in threads while the frames are written
    (the write releases the GIL; each hash holds it only briefly, one frame at a time). With ``meta`` and
    ``owner`` the trailer also holds the capture's journal record and the session it belongs to, so that the
    part can be recovered without the journal (labrig.archive.salvage)."""
    frames = np.ascontiguousarray(frames, dtype="<u2")
    with ThreadPoolExecutor(max_workers=workers) as ex:
        futures = [ex.submit(frame_digest, frames[i]) for i in range(frames.shape[0])] if checksum else []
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


def read_raw_trailer(path: Path) -> tuple[dict[str, Any], int]:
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


def read_raw_frames(path: Path, index: int | None) -> np.ndarray:
    trailer, _ = read_raw_trailer(path)
    shape = tuple(trailer["shape"])
    if index is None:
        return np.fromfile(path, dtype="<u2", count=math.prod(shape)).reshape(shape)
    one = math.prod(shape[1:])
    return np.fromfile(path, dtype="<u2", count=one, offset=2 * one * index).reshape(shape[1:])


# ------------------------------------------------------------------------------------------------------
# the journal


def journal_line(rec: dict[str, Any]) -> bytes:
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
