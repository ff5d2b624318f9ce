"""``labrig inspect SESSION.h5``: what a session holds, at a glance."""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "inspect", help="print what a session holds: provenance, steps, samples, captures, fits",
        description="Print a session archive's provenance, status, steps, samples, instruments, captures "
                    "(kind, sample, frames, exposure range), calibrations and analyses.")
    p.add_argument("session", help="the session file (SESSION.h5)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of text")
    p.add_argument("--superseded", action="store_true",
                   help="also list captures of step attempts that were interrupted and redone")
    p.set_defaults(func=run)


def _range(values: Any, unit: str) -> str:
    import numpy as np

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "-"
    lo, hi = float(v.min()), float(v.max())
    return f"{lo:.4g} {unit}" if lo == hi else f"{lo:.4g}..{hi:.4g} {unit}"


def summary(session: Any, *, superseded: bool = False) -> dict[str, Any]:
    """The session's contents as a plain dict (what ``inspect --json`` prints)."""
    caps = []
    for c in session.captures(superseded=superseded):
        pf = c.per_frame
        caps.append({"name": c.name, "kind": c.kind, "sample": c.sample, "step": c.step, "n_frames": c.n_frames,
                     "frame_shape": list(c.frame_shape), "superseded": c.superseded,
                     "exposure_s": _range(pf["exposure_s"], "s") if "exposure_s" in pf else "-",
                     "per_frame": sorted(pf)})
    analyses = {}
    for path in session.analyses():
        got = session.analysis(path)
        if got is not None:
            arrays, attrs = got
            analyses[path] = {"arrays": {k: list(v.shape) for k, v in arrays.items()},
                              "sources": attrs["sources"], "fingerprint": attrs["fingerprint"],
                              "attrs": {k: v for k, v in attrs.items() if k not in ("sources", "fingerprint")}}
    return {"path": str(session.path), "status": session.status, "status_reason": session.status_reason,
            "interrupted": session.interrupted, "provenance": session.provenance,
            "steps": [{"id": r.id, "status": r.status, "reason": r.reason, "started": r.started,
                       "finished": r.finished, "attempts": r.attempts} for r in session.steps],
            "current_step": session.current_step, "samples": session.samples(),
            "instruments": session.instruments(),
            "calibrations": {n: session.calibration(n) for n in session.calibrations()},
            "captures": caps, "analyses": analyses}


def _text(s: dict[str, Any]) -> str:
    out: list[str] = []
    p = s["provenance"]
    out.append(f"session   {s['path']}")
    out.append(f"protocol  {p.get('protocol')} (sha256 {str(p.get('protocol_sha256'))[:12]}), operator "
               f"{p.get('operator')}, created {p.get('created')}")
    out.append(f"software  labrig {p.get('labrig_version')}, python {p.get('python')}, numpy {p.get('numpy')}, "
               f"h5py {p.get('h5py')} (HDF5 {p.get('hdf5')}), host {p.get('hostname')}")
    if p.get("simulated"):
        out.append(f"simulated world, seed {p.get('seed')}")
    status = s["status"] + (f" ({s['status_reason']})" if s["status_reason"] else "")
    if s["interrupted"]:
        status += "; interrupted (not closed by its writer), resumable"
    out.append(f"status    {status}")
    out.append(f"steps     ({sum(r['status'] in ('done', 'skipped') for r in s['steps'])}/{len(s['steps'])} "
               f"finished, running: {s['current_step'] or '-'})")
    wid = max([len(r["id"]) for r in s["steps"]] + [8])
    for r in s["steps"]:
        extra = f"  {r['reason']}" if r["reason"] else ""
        tries = f"  x{r['attempts']}" if r["attempts"] > 1 else ""
        out.append(f"  {r['id']:<{wid}} {r['status']:<8}{tries}{extra}".rstrip())
    out.append(f"samples   ({len(s['samples'])})")
    for sid, a in s["samples"].items():
        rest = ", ".join(f"{k}={v}" for k, v in a.items() if k != "kind")
        out.append(f"  {sid:<16} {a['kind']:<10} {rest}")
    out.append(f"instruments ({len(s['instruments'])})")
    for name, ident in s["instruments"].items():
        keys = ("driver", "model", "serial", "firmware", "port")
        out.append(f"  {name:<16} " + "  ".join(f"{k}={ident[k]}" for k in keys if k in ident))
    caps = s["captures"]
    out.append(f"captures  ({len(caps)}, {sum(c['n_frames'] for c in caps)} frames)")
    if caps:
        w = {k: max([len(str(c[k] or "-")) for c in caps] + [len(k)]) for k in ("name", "kind", "sample", "step")}
        out.append(f"  {'name':<{w['name']}} {'kind':<{w['kind']}} {'sample':<{w['sample']}} "
                   f"{'step':<{w['step']}} {'frames':>6}  {'shape':<14} exposure")
        for c in caps:
            shape = "x".join(str(x) for x in c["frame_shape"])
            mark = " (superseded)" if c["superseded"] else ""
            out.append(f"  {c['name']:<{w['name']}} {c['kind']:<{w['kind']}} {c['sample'] or '-':<{w['sample']}} "
                       f"{c['step']:<{w['step']}} {c['n_frames']:>6}  {shape:<14} {c['exposure_s']}{mark}")
    out.append(f"calibrations ({len(s['calibrations'])})")
    for name, vals in s["calibrations"].items():
        out.append(f"  {name:<24} " + ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                                              for k, v in (vals or {}).items()))
    out.append(f"analyses  ({len(s['analyses'])})")
    for path, a in s["analyses"].items():
        arrays = ", ".join(f"{k}{tuple(v)}" for k, v in a["arrays"].items())
        out.append(f"  {path:<32} from {', '.join(a['sources']) or '-'}; fingerprint {a['fingerprint'][:12]}; "
                   f"{arrays}")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    from labrig.session import open_session

    with open_session(args.session, "r") as session:
        s = summary(session, superseded=args.superseded)
    print(json.dumps(s, indent=2, default=str) if args.json else _text(s))
    return 0
