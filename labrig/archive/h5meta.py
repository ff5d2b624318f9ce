"""Digests of an HDF5 file's metadata: every attribute value, group member and dataset layout a reader sees.

HDF5 1.10+ object headers carry checksums (the files are written with ``libver=("v110", "v110")``, so a
reader needs HDF5 1.10 or newer), but variable-length strings live in the global heap, which has none: a
session's strings are therefore stored fixed-length (UTF-8), inside the checksummed headers. Each object of a consolidated session also carries
``labrig_meta_xxh3``: the XXH3-128 of its attributes (names and values), and, for a group, its member names,
for a dataset its shape, dtype, chunks and filters. A flip that changes anything a reader sees changes a
digest; the root's ``meta_digests`` attribute says that every object must have one. Bulk data (frames,
per-frame and analysis arrays) has its own checksums and is not hashed here.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Iterable
from typing import Any

import h5py
import numpy as np
import xxhash

from labrig.archive.records import META_DIGEST_ATTR as DIGEST_ATTR
from labrig.archive.records import Problem

LIBVER = ("v110", "v110")  # object header checksums; readable by HDF5 1.10 and newer


def _value_bytes(v: Any) -> bytes:
    if isinstance(v, bytes):
        return b"b" + v
    if isinstance(v, str):
        return b"s" + v.encode("utf-8", "surrogatepass")
    a = np.asarray(v)
    if a.dtype.kind in "OSU":
        items = [x.decode("utf-8", "replace") if isinstance(x, bytes) else str(x) for x in a.ravel().tolist()]
        return b"l" + json.dumps([list(a.shape), items]).encode()
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return a.dtype.str.encode() + repr(a.shape).encode() + a.tobytes()


def object_digest(obj: Any) -> str:
    """XXH3-128 (hex) of what a reader sees of one group or dataset, bulk values aside."""
    return _digest(obj, ((name, obj.attrs[name]) for name in sorted(obj.attrs) if name != DIGEST_ATTR))


def _digest(obj: Any, attrs: Iterable[tuple[str, Any]]) -> str:
    """:func:`object_digest` of ``obj`` with its attributes' (name, value) given, in sorted order."""
    h = xxhash.xxh3_128()
    for name, value in attrs:
        h.update(b"\x00a" + name.encode() + b"\x00")
        h.update(_value_bytes(value))
    if isinstance(obj, h5py.Group):
        for name in sorted(obj):
            h.update(b"\x00m" + name.encode())
    else:
        h.update(f"\x00d{obj.shape}{obj.dtype.str}{obj.chunks}{obj.compression}{obj.scaleoffset}"
                 f"{obj.shuffle}".encode())
    return h.hexdigest()


def _fixed_attrs(obj: Any) -> list[tuple[str, Any]]:
    """:func:`_fix_strings` and the attributes' (name, value) as ``obj.attrs[name]`` reads them, each attribute
    opened once: a plain value is read from the open attribute as h5py's AttributeManager reads it (a zeroed
    array of its dtype, read with that dtype's HDF5 type; a scalar as arr[()]); the rest (empty, array-typed,
    variable-length strings, rewritten fixed-length first) through obj.attrs."""
    out: list[tuple[str, Any]] = []
    for name in sorted(obj.attrs):
        if name == DIGEST_ATTR:
            continue
        aid = obj.attrs.get_id(name)
        shape, dt = aid.shape, aid.dtype
        info = h5py.check_string_dtype(dt)
        if info is not None and info.length is None:
            del aid  # (closed first: an attribute deleted while open still reads back through its name)
            data, _ = fixed_string(obj.attrs[name])
            del obj.attrs[name]
            obj.attrs[name] = data
        elif shape is not None and dt.subdtype is None:
            arr = np.zeros(shape, dtype=dt)
            aid.read(arr, mtype=h5py.h5t.py_create(dt))
            out.append((name, arr[()] if arr.ndim == 0 else arr))
            continue
        out.append((name, obj.attrs[name]))
    return out


def _objects(f: Any) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = [("/", f)]
    f.visititems(lambda name, obj: out.append(("/" + name, obj)))
    return out


def _objects_outside(f: Any, kept: tuple[str, ...]) -> list[tuple[str, Any]]:
    """:func:`_objects` but for the subtrees below ``kept`` (paths ending in "/"), which are not opened: the
    objects reached by hard links, as H5Ovisit (visititems) reaches them."""
    out: list[tuple[str, Any]] = [("/", f)]

    def walk(g: Any, base: str) -> None:
        for name in g:
            path = base + name
            if (path + "/").startswith(kept) or not isinstance(g.get(name, getlink=True), h5py.HardLink):
                continue
            obj = g[name]
            out.append((path, obj))
            if isinstance(obj, h5py.Group):
                walk(obj, path + "/")

    walk(f, "/")
    return out


def fixed_string(values: Any) -> tuple[np.ndarray, Any]:
    """Strings (one or an array) as fixed-length UTF-8 for h5py: (data, dtype)."""
    a = np.asarray(values, dtype=object)
    enc = np.array([(x.decode() if isinstance(x, bytes) else str(x)).encode("utf-8") for x in a.ravel()],
                   dtype=object).reshape(a.shape)
    n = max([1, *(len(x) for x in enc.ravel())])
    dt = h5py.string_dtype("utf-8", n)
    return np.array(enc.tolist(), dtype=dt) if a.ndim else np.array(enc.item(), dtype=dt), dt


def _fix_strings(obj: Any) -> None:
    """Rewrite variable-length string attributes as fixed-length UTF-8: those live in the object header, under
    its checksum, where variable-length ones live in the global heap, which has none (a flipped length
    there can send HDF5 into a loop that never returns)."""
    for name in list(obj.attrs):
        info = h5py.check_string_dtype(obj.attrs.get_id(name).dtype)
        if info is not None and info.length is None:
            data, _ = fixed_string(obj.attrs[name])
            del obj.attrs[name]
            obj.attrs[name] = data


def stamp(f: Any, keep: Collection[str] = ()) -> None:
    """Write every object's digest (after everything else of the file is written); strings made fixed-length
    first (see _fix_strings). ``keep``: paths ("/session/captures/C1") of subtrees that were stamped before and
    not changed since (their attributes and members as they were), whose digests stand as they are: a
    consolidation restamps only what it wrote (a stored capture's ~15 objects cost ~0.5 ms each to digest), and
    does not open the kept subtrees' objects (visiting them cost as much as digesting the rest of a fit's close)."""
    f.attrs["meta_digests"] = np.int64(1)
    kept = tuple(k.rstrip("/") + "/" for k in keep)
    for _path, obj in (_objects_outside(f, kept) if kept else _objects(f)):
        obj.attrs[DIGEST_ATTR] = fixed_string(_digest(obj, _fixed_attrs(obj)))[0]


def check(f: Any, *, bulk: frozenset[str] = frozenset({"frames"})) -> list[Problem]:
    """Visit every object: read its attributes and (except the bulk datasets named in ``bulk``, which have
    their own checksums) its values, and compare its digest when the file carries them. Every failure is a
    Problem naming the object's path."""
    problems: list[Problem] = []
    try:
        required = "meta_digests" in f.attrs
        objects = _objects(f)
    except Exception as err:  # damaged metadata surfaces as h5py OSError/RuntimeError/KeyError of many kinds
        return [Problem("/", f"the file's structure cannot be traversed ({type(err).__name__}: {err})")]
    for path, obj in objects:
        try:
            stored = obj.attrs.get(DIGEST_ATTR)
            got = object_digest(obj)
            if isinstance(obj, h5py.Dataset) and path.rsplit("/", 1)[-1] not in bulk:
                obj[()]
        except Exception as err:  # as above
            problems.append(Problem(path, f"cannot be read ({type(err).__name__}: {err})"))
            continue
        if stored is None:
            if required:
                problems.append(Problem(path, "its metadata digest is missing (damaged)"))
            continue
        if (stored.decode() if isinstance(stored, bytes) else str(stored)) != got:
            problems.append(Problem(path, "metadata digest mismatch (xxh3): an attribute, member or layout of "
                                          "this object was changed or damaged"))
    return problems
