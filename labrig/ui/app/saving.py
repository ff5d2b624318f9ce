"""Keep what was decided in ``labrig app`` (issue 17, item 6): the basis, the region and the edit, with where the
basis came from.

- A **session** input: one analysis per sample at ``/analysis/app/<sample>`` (``labrig.session``'s
  ``write_analysis``): arrays ``melanin`` and ``hemoglobin`` (unit vectors R, G, B) and ``region`` (rows and
  columns ``r0, r1, c0, c1`` of the ICA run, when there is one); attrs ``basis_source`` (``ica``, ``manual``
  or ``default``), ``edit.*`` (the edit as ``labrig translucency`` takes it), ``ica_runs`` (the region history,
  JSON text), ``saved`` (UTC time), ``labrig_version``, ``input``. Its sources are the PP/PS pairs and white
  references the image was made of; captures are never touched. The session is only read while the app
  browses; its writer lock is taken for the save alone (``open_session(path, "a")``, the write, ``close``),
  so ``fit-psf``, ``resume`` and batch runs are not blocked. When another process holds the lock the save
  raises :class:`SaveRefused` and nothing is written (the page keeps its unsaved state).
- An **image** input: ``<out_dir>/<stem>.app.basis.json`` (what ``labrig translucency --basis FILE`` reads) and
  ``<stem>.app.json`` with the same record and the ``labrig translucency`` command that reproduces the export.

``labrig translucency SESSION.h5 --basis session`` reads the saved basis with :func:`session_basis`; the app
finds a saved decision again with :func:`find_saved` when it reopens the input, and shows the ICA runs it kept
(:func:`earlier_runs`: those this opening has not run again); a later save keeps them before this opening's runs,
so the region history grows across openings.
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import math
import os
from typing import Any

import numpy as np

from labrig.errors import ArchiveError, ConfigError, LabrigError

__all__ = ["ANALYSIS_ROOT", "SaveRefused", "classify", "save", "find_saved", "session_basis", "is_session",
           "earlier_runs"]

#: Where the app's decisions go in a session: /analysis/app/<sample>.
ANALYSIS_ROOT = "app"
#: The analysis path's segment for pairs recorded without a sample.
NO_SAMPLE = "_unnamed"
#: Two vectors are "the same" (the basis came from that ICA run or the defaults) within this (unit vectors).
SAME = 1e-9


class SaveRefused(LabrigError):
    """The session's writer lock is held by another process: nothing was saved."""


def is_session(path: str) -> bool:
    return path.lower().endswith((".h5", ".hdf5"))


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _unit(v: Any) -> list[float]:
    a = np.asarray(v, dtype=np.float64)
    return [float(x) for x in a / np.linalg.norm(a)]


def _same(a: Any, b: Any) -> bool:
    return a is not None and b is not None and float(np.max(np.abs(np.array(_unit(a)) - np.array(_unit(b))))) < SAME


def _run_key(run: dict[str, Any]) -> tuple:
    """A run's substance (not its time): two openings that ran ICA on the same region and got the same vectors
    ran the same run."""
    def r(v: Any) -> Any:
        return None if v is None else tuple(round(float(x), 12) for x in v)
    score = run.get("score_deg")
    return (r(run.get("region")), r(run.get("melanin")), r(run.get("hemoglobin")),
            None if score is None else round(float(score), 12))


def earlier_runs(saved: dict[str, Any] | None, state: Any) -> list[dict[str, Any]]:
    """The ICA runs a saved decision kept (``ica_runs``) that are not among ``state``'s runs, oldest first."""
    if not saved or not isinstance(saved.get("ica_runs"), list):
        return []
    now = {_run_key(r.as_dict()) for r in getattr(state, "runs", [])}
    out, seen = [], set()
    for run in saved["ica_runs"]:
        if not isinstance(run, dict):
            continue
        try:
            k = _run_key(run)
        except (TypeError, ValueError):
            continue
        if k not in now and k not in seen:
            seen.add(k)
            out.append(run)
    return out


def classify(state: Any, bm: np.ndarray, bh: np.ndarray,
             earlier: list[dict[str, Any]] | None = None) -> tuple[str, list[int] | None]:
    """Where the basis came from: ``("ica", region)`` when it is an ICA run's pair (the latest such run of this
    opening, else of the ``earlier`` runs a saved decision kept), ``("default", None)`` for the published
    defaults, else ``("manual", region of the latest ICA run)`` (the run the user started from)."""
    runs = list(getattr(state, "runs", []))
    for run in [*reversed([r.as_dict() for r in runs]), *reversed(earlier or [])]:
        if _same(bm, run.get("melanin")) and _same(bh, run.get("hemoglobin")):
            reg = run.get("region")
            return "ica", None if reg is None else [int(v) for v in reg]
    if _same(bm, state.default.melanin) and _same(bh, state.default.hemoglobin):
        return "default", None
    last = runs[-1] if runs else None
    return "manual", None if last is None or last.region is None else [int(v) for v in last.region]


def json_safe(x: Any) -> Any:
    """JSON-safe: NaN and Inf as None (in dicts, lists and tuples too)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def record(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any,
           earlier: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The decision as JSON: basis, its source and region, the edit, the ICA history (the ``earlier`` runs an
    earlier save kept, then this opening's) and the provenance."""
    from labrig import __version__

    source, region = classify(state, bm, bh, earlier)
    return json_safe({
        "basis": {"melanin": _unit(bm), "hemoglobin": _unit(bh)}, "basis_source": source, "region": region,
        "edit": {k: getattr(edit, k) for k in ("scale", "target", "melanin", "hemoglobin", "shading", "max_gain")},
        "ica_runs": [*(earlier or []), *(r.as_dict() for r in getattr(state, "runs", []))], "saved": _now(), "labrig_version": __version__,
        "input": os.path.abspath(state.path), "sample": getattr(state, "sample", None)})


# ------------------------------------------------------------------ sessions


def _pairs(session: Any, sample: str | None) -> tuple[str | None, list[str]]:
    pairs = session.captures(kind="pair", sample=sample)
    if not pairs:
        raise ArchiveError("the session holds no PP/PS pair to save a basis for", path=str(session.path))
    samples = sorted({c.sample for c in pairs}, key=str)
    if len(samples) > 1:
        raise ConfigError(f"the session holds pairs of {', '.join(map(str, samples))}; choose one with --sample",
                          source="--sample")
    whites = [c.name for c in session.captures(kind="white")]
    return samples[0], [c.name for c in pairs] + whites


def analysis_path(sample: str | None) -> str:
    return f"{ANALYSIS_ROOT}/{sample if sample is not None else NO_SAMPLE}"


def _locked(err: BaseException) -> bool:
    return ("open for writing" in str(err) or isinstance(err, BlockingIOError)
            or (isinstance(err, OSError) and err.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES)))


def save_session(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any,
                 earlier: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Write the decision into ``/analysis/app/<sample>`` of the session, holding its writer lock only for the
    write. Raises :class:`SaveRefused` (nothing written) when another process holds the lock."""
    from labrig.session import open_session

    rec = record(state, bm, bh, edit, earlier)
    try:
        session = open_session(state.path, "a")
    except (ArchiveError, OSError) as err:
        if _locked(err):
            raise SaveRefused(f"{state.path} is open for writing in another process (a capture, fit-psf, resume "
                              "or batch run holds its lock); nothing was saved. The basis, region and edit stay in "
                              "this page: save again when that process has finished") from None
        raise
    try:
        sample, sources = _pairs(session, state.sample)
        path = analysis_path(sample)
        arrays = {"melanin": np.array(rec["basis"]["melanin"]), "hemoglobin": np.array(rec["basis"]["hemoglobin"])}
        if rec["region"] is not None:
            arrays["region"] = np.array(rec["region"], dtype=np.int64)
        attrs = {"basis_source": rec["basis_source"], "edit": rec["edit"], "ica_runs": json.dumps(rec["ica_runs"]),
                 "saved": rec["saved"], "labrig_version": rec["labrig_version"], "input": rec["input"],
                 "written_by": "labrig app"}
        fingerprint = hashlib.sha256(json.dumps({k: rec[k] for k in ("basis", "region", "edit")} | {
            "sources": sources}, sort_keys=True).encode()).hexdigest()
        session.write_analysis(path, arrays, attrs, sources=sources, fingerprint=fingerprint)
    finally:
        session.close()
    return {**rec, "saved_to": "session", "session": state.path, "analysis": f"/analysis/{path}"}


def _from_analysis(found: tuple[dict[str, np.ndarray], dict[str, Any]], where: str) -> dict[str, Any]:
    arrays, attrs = found
    edit = {k[len("edit."):]: v for k, v in attrs.items() if k.startswith("edit.")}
    try:
        runs = json.loads(attrs.get("ica_runs", "[]"))
    except (TypeError, json.JSONDecodeError):
        runs = []
    region = arrays.get("region")
    return json_safe({"basis": {"melanin": [float(v) for v in arrays["melanin"]],
                              "hemoglobin": [float(v) for v in arrays["hemoglobin"]]},
                    "basis_source": attrs.get("basis_source"), "region": None if region is None else
                    [int(v) for v in region], "edit": edit, "ica_runs": runs, "saved": attrs.get("saved"),
                    "labrig_version": attrs.get("labrig_version"), "analysis": where})


def read_session(path: str, sample: str | None = None) -> dict[str, Any] | None:
    """The decision saved in a session (read-only), or None. ``sample`` None: the one sample saved (an error
    when several were and none is named)."""
    from labrig.session import open_session

    with open_session(path, "r") as session:
        saved = sorted(a for a in session.analyses() if a.startswith(ANALYSIS_ROOT + "/") and a.count("/") == 1)
        if sample is not None:
            want = analysis_path(sample)
        elif not saved:
            return None
        elif len(saved) == 1:
            want = saved[0]
        else:
            try:  # the sample the session's pairs are of, when they are of one
                want = analysis_path(_pairs(session, None)[0])
            except LabrigError:
                raise ConfigError(f"{path} holds bases saved by labrig app for "
                                  f"{', '.join(a.split('/')[1] for a in saved)}; choose one with --sample",
                                  source="--basis session") from None
        found = session.analysis(want)
        if found is None or "melanin" not in found[0] or "hemoglobin" not in found[0]:
            return None
        return _from_analysis(found, f"/analysis/{want}")


def session_basis(path: str, sample: str | None = None) -> tuple[tuple[float, ...], tuple[float, ...], dict]:
    """``labrig translucency SESSION.h5 --basis session``: (b_M, b_H, the saved record). A clear error when the
    input is not a session or it holds no basis saved by ``labrig app``."""
    if not is_session(path):
        raise ConfigError(f"--basis session reads the basis labrig app saved in a session; {path} is not a "
                          "SESSION.h5 (use --basis FILE with the app's NAME.app.basis.json)", source="--basis")
    if not os.path.isfile(path):
        raise ConfigError(f"no such file {path}", source="INPUT")
    rec = read_session(path, sample)
    if rec is None:
        which = f" for sample {sample!r}" if sample else ""
        raise ConfigError(f"{path} holds no basis saved by labrig app{which} (/analysis/{ANALYSIS_ROOT}/...); save "
                          "one with the app's Save button, or use --basis ica|default|FILE", source="--basis")
    return tuple(rec["basis"]["melanin"]), tuple(rec["basis"]["hemoglobin"]), rec


# ------------------------------------------------------------------ image files


def image_files(state: Any, out_dir: str) -> tuple[str, str]:
    stem = os.path.splitext(os.path.basename(state.path))[0]
    return os.path.join(out_dir, stem + ".app.basis.json"), os.path.join(out_dir, stem + ".app.json")


def command(state: Any, out: str, basis_file: str, edit: Any, region: list[int] | None) -> list[str]:
    """The ``labrig translucency`` command that reproduces the export with the saved basis (``--region`` only
    records where ICA ran: with ``--basis FILE`` it changes nothing)."""
    cmd = ["labrig", "translucency", state.path, "-o", out, "--source-psf", state.source_text,
           "--pixel-mm", repr(state.pixel_mm), "--basis", basis_file, *edit.cli_args()]
    if region is not None:
        cmd += ["--region", ",".join(str(v) for v in region)]
    if getattr(state, "sample", None) is not None:
        cmd += ["--sample", state.sample]
    if getattr(state, "extinction", None) is not None:
        cmd += ["--extinction", repr(state.extinction)]
    return cmd


def save_image(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any, out_dir: str,
               earlier: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Beside the outputs: the basis JSON and a sidecar with the decision and the reproducing command."""
    rec = record(state, bm, bh, edit, earlier)
    basis_file, sidecar = image_files(state, out_dir)
    stem = os.path.splitext(os.path.basename(state.path))[0]
    rec["command"] = command(state, os.path.join(out_dir, stem + "-edited.png"), basis_file, edit, rec["region"])
    rec["basis_file"] = basis_file
    for path, obj in ((basis_file, rec["basis"]), (sidecar, rec)):
        tmp = path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)
        os.replace(tmp, path)
    return {**rec, "saved_to": "files", "sidecar": sidecar}


def save(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any, out_dir: str,
         earlier: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Save into the session (a session input) or beside the outputs (an image); ``earlier``: the ICA runs an
    earlier save kept that this opening has not run (:func:`earlier_runs`), kept before this opening's."""
    if is_session(state.path):
        return save_session(state, bm, bh, edit, earlier)
    return save_image(state, bm, bh, edit, out_dir, earlier)


def find_saved(state: Any, out_dir: str) -> dict[str, Any] | None:
    """What an earlier save left for this input (read-only), or None; unreadable leftovers are reported in
    ``error`` rather than raised (the app opens anyway)."""
    try:
        if is_session(state.path):
            return read_session(state.path, getattr(state, "sample", None))
        _basis, sidecar = image_files(state, out_dir)
        if not os.path.isfile(sidecar):
            return None
        with open(sidecar, encoding="utf-8") as fh:
            rec = json.load(fh)
        if os.path.abspath(str(rec.get("input"))) != os.path.abspath(state.path):
            return None
        b = rec.get("basis") or {}
        if not (isinstance(b.get("melanin"), list) and isinstance(b.get("hemoglobin"), list)):
            return None
        return {**rec, "sidecar": sidecar}
    except (LabrigError, OSError, ValueError, KeyError) as err:
        return {"error": f"the saved decision could not be read: {err}"}
