"""``labrig verify SESSION.h5``: check a session archive; exit 1 and say where on any damage."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "verify", help="check a session file: structure, frame counts, per-dataset checksums",
        description="Check a session archive: its structure, the frame count of every capture against its "
                    "per-frame metadata, and the XXH3-128 checksum of every frame stack, per-frame dataset and analysis "
                    "array. Exits 0 when intact, 1 on any damage (each problem printed with its HDF5 path).")
    p.add_argument("session", help="the session file (SESSION.h5)")
    p.add_argument("-q", "--quiet", action="store_true", help="print only problems")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from labrig.errors import ArchiveError
    from labrig.session import open_session

    try:
        session = open_session(args.session, "r")
    except ArchiveError as err:
        print(f"{args.session}: DAMAGED: {err}")
        return 1
    with session:
        problems = session.verify()
        caps = session.captures(superseded=True)
        n_frames = sum(c.n_frames for c in caps)
        n_analyses = len(session.analyses())
        notes = session.recovery_notes
        unhashed = [c.name for c in caps if c.checksum is None]
        if unhashed:
            notes.append(f"{len(unhashed)} capture(s) committed without a checksum (checksum='close'); closing the "
                         "session (open_session(path, 'a').close()) hashes them")
        interrupted = session.interrupted
    if problems:
        for p in problems:
            print(f"{args.session}: {p.where}: {p.message}")
        print(f"{args.session}: DAMAGED: {len(problems)} problem(s)")
        return 1
    if not args.quiet:
        print(f"{args.session}: OK: {len(caps)} capture(s), {n_frames} frame(s), {n_analyses} analysis(es) "
              "checked")
        if interrupted:
            print(f"{args.session}: note: left by a writer that did not close it (killed?); everything committed "
                  "is intact; `labrig resume` or open_session(path, 'a') continues and consolidates it")
        for note in notes:
            print(f"{args.session}: note: {note}")
    return 0
