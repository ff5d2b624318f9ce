"""Keep what was decided in ``labrig app`` (issue 17, item 6): the basis, the region and the edit, with where the
basis came from, and every earlier decision.

- A **session** input: each save appends ``/analysis/app/<sample>/save-NNN`` (001, 002, ...) and rewrites
  ``/analysis/app/<sample>``, the latest (``save`` its number, ``latest_save`` its entry): arrays ``melanin`` and
  ``hemoglobin`` (unit vectors R, G, B), ``region`` (rows and columns ``r0, r1, c0, c1`` of the ICA run's box, when
  there is one) and, for a painted region, ``region_mask`` (bool, the image's size); attrs ``basis_source``
  (``ica``, ``manual``, ``default`` or ``reference``), ``melanin_source``, ``hemoglobin_source``, ``edit.*`` (the
  edit as ``labrig translucency`` takes it), ``region_kind`` (``auto``, ``rect``, ``brush``), ``brush`` (the
  strokes, JSON text), ``ica_runs`` (the region history, JSON text), ``hemoglobin_reference`` (the third handle's
  record, JSON text), ``saved`` (UTC time), ``labrig_version``, ``input``. Its sources are the PP/PS pairs and
  white references the image was made of; captures are never touched. A decision saved before there was a history
  becomes ``save-001``. The session is only read while the app browses; its writer lock is taken for the save
  alone (``open_session(path, "a")``, the writes, ``close``), so ``fit-psf``, ``resume`` and batch runs are not
  blocked. When another process holds the lock the save raises :class:`SaveRefused` and nothing is written (the
  page keeps its unsaved state).
- An **image** input: ``<out_dir>/<stem>.app.basis.json`` (what ``labrig translucency --basis FILE`` reads),
  ``<stem>.app.json`` with the same record and the ``labrig translucency`` command that reproduces the export, and
  ``<stem>.app.region.png`` for a painted region (``--region FILE``); each save also goes to
  ``<stem>.app-history/NNN.json``, ``NNN.basis.json`` (and ``NNN.region.png``), its command naming those files.

``labrig translucency SESSION.h5 --basis session`` reads the latest saved basis with :func:`session_basis`
(``save=N``: an earlier one); the app finds a saved decision again with :func:`find_saved` when it reopens the
input (with ``saves``, the history), and shows the ICA runs it kept (:func:`earlier_runs`: those this opening has
not run again); a later save keeps them before this opening's runs, so the region history grows across openings.
"""

from __future__ import annotations

import contextlib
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
           "earlier_runs", "read_session", "save_name", "history_dir"]

#: Where the app's decisions go in a session: /analysis/app/<sample>.
ANALYSIS_ROOT = "app"
#: The analysis path's segment for pairs recorded without a sample.
NO_SAMPLE = "_unnamed"
#: A history entry's name below /analysis/app/<sample>: save-001, save-002, ...
SAVE_PREFIX = "save-"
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
    """A run's substance (not its time): two openings that ran ICA on the same region (the same box and, painted,
    the same strokes) and got the same vectors ran the same run. (Not its ``kind``: runs saved before there were
    kinds have none.)"""
    def r(v: Any) -> Any:
        return None if v is None else tuple(round(float(x), 12) for x in v)
    score = run.get("score_deg")
    brush = run.get("brush")
    return (r(run.get("region")), r(run.get("melanin")), r(run.get("hemoglobin")),
            None if score is None else round(float(score), 12),
            None if not brush else json.dumps(brush, sort_keys=True))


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


def classify(state: Any, bm: np.ndarray, bh: np.ndarray, earlier: list[dict[str, Any]] | None = None,
             current: dict[str, Any] | None = None, reference: np.ndarray | None = None) -> dict[str, Any]:
    """Where the basis came from, and the region recorded with it.

    ``basis_source``: ``ica`` when the pair is an ICA run's (``current``, the run the page has selected, first;
    then the latest such run of this opening, then of the ``earlier`` runs a saved decision kept); ``default``
    for the published defaults; ``reference`` when b_H is the hemoglobin direction measured by pressure blanching
    (``reference``, the third handle); else ``manual``. Each vector's own source is ``melanin_source`` /
    ``hemoglobin_source`` (``ica``, ``default``, ``reference`` (b_H only) or ``manual``). ``run``: the ICA run whose
    region is recorded (the matching run; else ``current``, the run the hand adjustment started from; else this
    opening's latest), ``region`` its box [r0, r1, c0, c1] (None for none)."""
    runs = [r.as_dict() for r in getattr(state, "runs", [])]
    order = [*([current] if current else []), *reversed(runs), *reversed(earlier or [])]
    picked: dict[str, Any] | None = None
    for run in order:
        if _same(bm, run.get("melanin")) and _same(bh, run.get("hemoglobin")):
            picked = run
            break

    def one(v: np.ndarray, key: str) -> str:
        if any(_same(v, run.get(key)) for run in order):
            return "ica"
        if _same(v, getattr(state.default, key)):
            return "default"
        if key == "hemoglobin" and reference is not None and _same(v, reference):
            return "reference"
        return "manual"

    m_src, h_src = ("ica", "ica") if picked is not None else (one(bm, "melanin"), one(bh, "hemoglobin"))
    if picked is not None:
        source = "ica"
    elif m_src == h_src == "default":
        source = "default"
    elif h_src == "reference":
        source = "reference"
    else:
        source = "manual"
    run = picked if picked is not None else None if source == "default" else current or (runs[-1] if runs else None)
    reg = None if run is None or run.get("region") is None else [int(v) for v in run["region"]]
    return {"basis_source": source, "melanin_source": m_src, "hemoglobin_source": h_src, "run": run,
            "region": reg}


def json_safe(x: Any) -> Any:
    """JSON-safe: NaN and Inf as None (in dicts, lists and tuples too)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def _ref_dict(reference: Any) -> dict[str, Any] | None:
    """The third handle as Save keeps it (labrig.ui.app.reference.Reference.as_dict), None without a record."""
    if reference is None or getattr(reference, "record", None) is None:
        return None
    return {k: v for k, v in reference.as_dict().items() if k != "reason"}


def record(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any, earlier: list[dict[str, Any]] | None = None,
           current: dict[str, Any] | None = None, reference: Any = None) -> dict[str, Any]:
    """The decision as JSON: basis, its source and region (a painted region's brush too), the edit, the ICA
    history (the ``earlier`` runs an earlier save kept, then this opening's), the hemoglobin reference record
    (the third handle, when there is one) and the provenance."""
    from labrig import __version__

    ref = _ref_dict(reference)
    c = classify(state, bm, bh, earlier, current, None if ref is None else reference.vector)
    run = c["run"] or {}
    return json_safe({
        "basis": {"melanin": _unit(bm), "hemoglobin": _unit(bh)}, "basis_source": c["basis_source"],
        "melanin_source": c["melanin_source"], "hemoglobin_source": c["hemoglobin_source"], "region": c["region"],
        "region_kind": run.get("kind", "rect" if c["region"] is not None else None) if c["run"] else None,
        "brush": run.get("brush"), "region_pixels": run.get("pixels"), "region_time": run.get("time"),
        "edit": {k: getattr(edit, k) for k in ("scale", "target", "melanin", "hemoglobin", "shading", "max_gain")},
        "ica_runs": [*(earlier or []), *(r.as_dict() for r in getattr(state, "runs", []))],
        "hemoglobin_reference": ref, "saved": _now(), "labrig_version": __version__,
        "input": os.path.abspath(state.path), "sample": getattr(state, "sample", None)})


def region_mask(state: Any, rec: dict[str, Any]) -> np.ndarray | None:
    """The painted region of a record (its brush, full resolution), or None for a rectangle or none."""
    from labrig.ui.app.state import run_mask

    return None if not rec.get("brush") else run_mask(rec, (state.h, state.w))


# ------------------------------------------------------------------ sessions


def _pairs(session: Any, sample: str | None) -> tuple[str | None, list[str]]:
    """The sample and the captures a basis saved for it was made from: its unpressed pairs (as labrig
    translucency reads them; pressed pairs are another state of the skin) and the white references."""
    from labrig.ui.commands.hemoglobin_ref import unpressed_pairs

    pairs, _pressed = unpressed_pairs(session, sample)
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


def save_name(n: int) -> str:
    """A history entry's segment below /analysis/app/<sample>: save-001, save-002, ..."""
    return f"{SAVE_PREFIX}{n:03d}"


def _save_numbers(session: Any, path: str) -> list[int]:
    out = []
    for a in session.analyses():
        if a.startswith(path + "/" + SAVE_PREFIX) and a.count("/") == path.count("/") + 1:
            tail = a[len(path) + 1 + len(SAVE_PREFIX):]
            if tail.isdigit():
                out.append(int(tail))
    return sorted(out)


def _locked(err: BaseException) -> bool:
    return ("open for writing" in str(err) or isinstance(err, BlockingIOError)
            or (isinstance(err, OSError) and err.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES)))


def _user_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    """An analysis' attributes without the archive's own (written again by write_analysis)."""
    return {k: v for k, v in attrs.items() if k not in ("sources", "fingerprint", "created", "arrays")}


def save_session(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any,
                 earlier: list[dict[str, Any]] | None = None, current: dict[str, Any] | None = None,
                 reference: Any = None) -> dict[str, Any]:
    """Append the decision to the session's history, ``/analysis/app/<sample>/save-NNN``, and make it the latest,
    ``/analysis/app/<sample>`` (what ``--basis session`` and a reopened app read; its ``save`` names the entry),
    holding the writer lock only for the write. Raises :class:`SaveRefused` (nothing written) when another
    process holds the lock. A decision saved before there was a history is kept as ``save-001`` first."""
    from labrig.session import open_session

    rec = record(state, bm, bh, edit, earlier, current, reference)
    mask = region_mask(state, rec)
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
        numbers = _save_numbers(session, path)
        old = session.analysis(path)
        if old is not None and not numbers:  # a save from before the history: kept as the first entry
            arrays0, attrs0 = old
            session.write_analysis(f"{path}/{save_name(1)}", arrays0, {**_user_attrs(attrs0), "save": 1},
                                   sources=attrs0["sources"], fingerprint=attrs0["fingerprint"] + "-1")
            numbers = [1]
        n = (numbers[-1] if numbers else 0) + 1
        rec["save"] = n
        rec["history"] = [f"/analysis/{path}/{save_name(k)}" for k in [*numbers, n]]
        arrays = {"melanin": np.array(rec["basis"]["melanin"]), "hemoglobin": np.array(rec["basis"]["hemoglobin"])}
        if rec["region"] is not None:
            arrays["region"] = np.array(rec["region"], dtype=np.int64)
        if mask is not None:
            arrays["region_mask"] = mask
        attrs: dict[str, Any] = {
            "basis_source": rec["basis_source"], "melanin_source": rec["melanin_source"],
            "hemoglobin_source": rec["hemoglobin_source"], "edit": rec["edit"],
            "ica_runs": json.dumps(rec["ica_runs"]), "saved": rec["saved"], "labrig_version": rec["labrig_version"],
            "input": rec["input"], "written_by": "labrig app", "save": n}
        if rec["region_kind"] is not None:
            attrs["region_kind"] = rec["region_kind"]
        if rec["brush"] is not None:
            attrs["brush"] = json.dumps(rec["brush"])
            attrs["region_pixels"] = int(rec["region_pixels"] or 0)
        if rec["hemoglobin_reference"] is not None:
            attrs["hemoglobin_reference"] = json.dumps(rec["hemoglobin_reference"])
        fingerprint = hashlib.sha256(json.dumps({k: rec[k] for k in ("basis", "region", "edit", "brush")} | {
            "sources": sources}, sort_keys=True).encode()).hexdigest()
        # the history entry first, then the latest (the group itself) naming it
        session.write_analysis(f"{path}/{save_name(n)}", arrays, attrs, sources=sources,
                               fingerprint=f"{fingerprint}-{n}")
        session.write_analysis(path, arrays, {**attrs, "latest_save": f"{path}/{save_name(n)}"}, sources=sources,
                               fingerprint=fingerprint)
    finally:
        session.close()
    return {**rec, "saved_to": "session", "session": state.path, "analysis": f"/analysis/{path}",
            "save_analysis": f"/analysis/{path}/{save_name(n)}"}


def _from_analysis(found: tuple[dict[str, np.ndarray], dict[str, Any]], where: str) -> dict[str, Any]:
    arrays, attrs = found
    edit = {k[len("edit."):]: v for k, v in attrs.items() if k.startswith("edit.")}

    def js(key: str, default: Any) -> Any:
        try:
            return json.loads(attrs[key]) if key in attrs else default
        except (TypeError, json.JSONDecodeError):
            return default
    region = arrays.get("region")
    return json_safe({"basis": {"melanin": [float(v) for v in arrays["melanin"]],
                                "hemoglobin": [float(v) for v in arrays["hemoglobin"]]},
                      "basis_source": attrs.get("basis_source"), "melanin_source": attrs.get("melanin_source"),
                      "hemoglobin_source": attrs.get("hemoglobin_source"),
                      "region": None if region is None else [int(v) for v in region],
                      "region_kind": attrs.get("region_kind", None if region is None else "rect"),
                      "brush": js("brush", None), "region_pixels": attrs.get("region_pixels"),
                      "edit": edit, "ica_runs": js("ica_runs", []), "hemoglobin_reference": js("hemoglobin_reference",
                                                                                                None),
                      "saved": attrs.get("saved"), "labrig_version": attrs.get("labrig_version"),
                      "save": attrs.get("save"), "analysis": where})


def _history(session: Any, path: str) -> list[dict[str, Any]]:
    """The saves kept under ``path``, oldest first: number, time, sources and the basis and edit."""
    out = []
    for n in _save_numbers(session, path):
        found = session.analysis(f"{path}/{save_name(n)}")
        if found is None or "melanin" not in found[0] or "hemoglobin" not in found[0]:
            continue
        r = _from_analysis(found, f"/analysis/{path}/{save_name(n)}")
        out.append({k: r[k] for k in ("save", "saved", "basis_source", "region", "region_kind", "basis", "edit",
                                      "analysis")} | {"save": n})
    return out


def read_session(path: str, sample: str | None = None, save: int | None = None) -> dict[str, Any] | None:
    """The decision saved in a session (read-only): the latest, or history entry ``save``; None when none was
    saved. ``sample`` None: the one sample saved (an error when several were and none is named). The record's
    ``saves`` lists the history."""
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
        history = _history(session, want)
        # a save from before the history is the group itself, offered as save 1
        at = want if save is None or (not history and save == 1) else f"{want}/{save_name(save)}"
        found = session.analysis(at)
        if found is None and save is not None:
            have = ", ".join(str(h["save"]) for h in history) or "none"
            raise ConfigError(f"{path} holds no save {save} of labrig app in /analysis/{want} (saves: {have})",
                              source="--basis session")
        if found is None or "melanin" not in found[0] or "hemoglobin" not in found[0]:
            return None
        rec = _from_analysis(found, f"/analysis/{at}")
        if rec.get("save") is None:  # a save from before the history: the one save there is
            rec["save"] = history[-1]["save"] if history else 1
        rec["saves"] = history or [{k: rec.get(k) for k in ("save", "saved", "basis_source", "region",
                                                            "region_kind", "basis", "edit", "analysis")}]
        rec["latest"] = save is None or not history or save == history[-1]["save"]
        return rec


def session_basis(path: str, sample: str | None = None,
                  save: int | None = None) -> tuple[tuple[float, ...], tuple[float, ...], dict]:
    """``labrig translucency SESSION.h5 --basis session``: (b_M, b_H, the saved record), the latest save or
    history entry ``save``. A clear error when the input is not a session or it holds no basis saved by
    ``labrig app``."""
    if not is_session(path):
        raise ConfigError(f"--basis session reads the basis labrig app saved in a session; {path} is not a "
                          "SESSION.h5 (use --basis FILE with the app's NAME.app.basis.json)", source="--basis")
    if not os.path.isfile(path):
        raise ConfigError(f"no such file {path}", source="INPUT")
    if save is not None and (isinstance(save, bool) or not isinstance(save, int) or save < 1):
        raise ConfigError(f"a save number is a whole number from 1, got {save!r}", source="--basis session")
    rec = read_session(path, sample, save)
    if rec is None:
        which = f" for sample {sample!r}" if sample else ""
        raise ConfigError(f"{path} holds no basis saved by labrig app{which} (/analysis/{ANALYSIS_ROOT}/...); save "
                          "one with the app's Save button, or use --basis ica|default|FILE", source="--basis")
    return tuple(rec["basis"]["melanin"]), tuple(rec["basis"]["hemoglobin"]), rec


# ------------------------------------------------------------------ image files


def image_files(state: Any, out_dir: str) -> tuple[str, str]:
    stem = os.path.splitext(os.path.basename(state.path))[0]
    return os.path.join(out_dir, stem + ".app.basis.json"), os.path.join(out_dir, stem + ".app.json")


def history_dir(state: Any, out_dir: str) -> str:
    """An image input's save history: ``<out_dir>/<stem>.app-history/NNN.json`` (+ ``NNN.basis.json``,
    ``NNN.region.png``)."""
    stem = os.path.splitext(os.path.basename(state.path))[0]
    return os.path.join(out_dir, stem + ".app-history")


def command(state: Any, out: str, basis_file: str, edit: Any, region: list[int] | str | None) -> list[str]:
    """The ``labrig translucency`` command that reproduces the export with the saved basis (``--region`` only
    records where ICA ran: with ``--basis FILE`` it changes nothing): ``region`` rows and columns, or a mask
    file (a painted region)."""
    cmd = ["labrig", "translucency", state.path, "-o", out, "--source-psf", state.source_text,
           "--pixel-mm", repr(state.pixel_mm), "--basis", basis_file, *edit.cli_args()]
    if isinstance(region, str):
        cmd += ["--region", region]
    elif region is not None:
        cmd += ["--region", ",".join(str(v) for v in region)]
    if getattr(state, "sample", None) is not None:
        cmd += ["--sample", state.sample]
    if getattr(state, "extinction", None) is not None:
        cmd += ["--extinction", repr(state.extinction)]
    return cmd


def _write_json(path: str, obj: Any) -> None:
    """Atomically: a temporary file of this process's own in the same folder, renamed over ``path``."""
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tmp", dir=os.path.dirname(path) or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def _claim_number(folder: str, n: int) -> int:
    """The first save number from ``n`` whose ``NNN.json`` this process creates (O_EXCL): two app processes
    saving beside the same image take different numbers instead of overwriting each other's entry."""
    while True:
        try:
            os.close(os.open(os.path.join(folder, f"{n:03d}.json"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            return n
        except FileExistsError:
            n += 1


def _image_numbers(folder: str) -> list[int]:
    if not os.path.isdir(folder):
        return []
    return sorted(int(f[:-5]) for f in os.listdir(folder) if f.endswith(".json") and f[:-5].isdigit())


def _legacy_image_save(state: Any, out_dir: str, folder: str) -> None:
    """A sidecar from before the history: kept as 001 (its basis beside it, its command pointing there)."""
    basis_file, sidecar = image_files(state, out_dir)
    try:
        with open(sidecar, encoding="utf-8") as fh:
            old = json.load(fh)
    except (OSError, ValueError):
        return
    if not isinstance(old, dict) or "save" in old or not isinstance(old.get("basis"), dict):
        return
    os.makedirs(folder, exist_ok=True)
    b1 = os.path.join(folder, "001.basis.json")
    _write_json(b1, old["basis"])
    cmd = old.get("command")
    if isinstance(cmd, list) and "--basis" in cmd and cmd.index("--basis") + 1 < len(cmd):
        cmd[cmd.index("--basis") + 1] = b1
    _write_json(os.path.join(folder, "001.json"), {**old, "save": 1, "basis_file": b1})


def save_image(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any, out_dir: str,
               earlier: list[dict[str, Any]] | None = None, current: dict[str, Any] | None = None,
               reference: Any = None) -> dict[str, Any]:
    """Beside the outputs: the latest decision (``STEM.app.basis.json``, ``STEM.app.json`` with the reproducing
    command, ``STEM.app.region.png`` for a painted region) and the same appended to the history
    (``STEM.app-history/NNN.json``, ``NNN.basis.json``, ``NNN.region.png``, each command naming its own files)."""
    rec = record(state, bm, bh, edit, earlier, current, reference)
    mask = region_mask(state, rec)
    basis_file, sidecar = image_files(state, out_dir)
    stem = os.path.splitext(os.path.basename(state.path))[0]
    folder = history_dir(state, out_dir)
    numbers = _image_numbers(folder)
    if not numbers and os.path.isfile(sidecar):
        _legacy_image_save(state, out_dir, folder)
        numbers = _image_numbers(folder)
    os.makedirs(folder, exist_ok=True)
    n = _claim_number(folder, (numbers[-1] if numbers else 0) + 1)
    out = os.path.join(out_dir, stem + "-edited.png")
    entries = []
    for b_path, s_path, m_path in ((os.path.join(folder, f"{n:03d}.basis.json"), os.path.join(folder, f"{n:03d}.json"),
                                    os.path.join(folder, f"{n:03d}.region.png")),
                                   (basis_file, sidecar, os.path.join(out_dir, stem + ".app.region.png"))):
        if mask is not None:
            write_mask(m_path, mask)
        region = m_path if mask is not None else rec["region"]
        entry = {**rec, "save": n, "basis_file": b_path, "region_file": m_path if mask is not None else None,
                 "command": command(state, out, b_path, edit, region)}
        _write_json(b_path, rec["basis"])
        entries.append((s_path, entry))
    stale = os.path.join(out_dir, stem + ".app.region.png")
    if mask is None and os.path.isfile(stale):  # an earlier save's painted region: not the latest's any more
        os.remove(stale)
    history = [os.path.join(folder, f"{k:03d}.json") for k in [*numbers, n]]
    for s_path, entry in entries:
        _write_json(s_path, {**entry, "history": history})
    latest = entries[-1][1]
    return {**latest, "history": history, "saved_to": "files", "sidecar": sidecar, "save_file": entries[0][0]}


def write_mask(path: str, mask: np.ndarray) -> None:
    from labrig.region_mask import write_mask as _w

    _w(path, mask)


def save(state: Any, bm: np.ndarray, bh: np.ndarray, edit: Any, out_dir: str,
         earlier: list[dict[str, Any]] | None = None, current: dict[str, Any] | None = None,
         reference: Any = None) -> dict[str, Any]:
    """Save into the session (a session input) or beside the outputs (an image); ``earlier``: the ICA runs an
    earlier save kept that this opening has not run (:func:`earlier_runs`), kept before this opening's;
    ``current``: the ICA run the page has selected (its region is recorded with a hand-made basis);
    ``reference``: the third handle (labrig.ui.app.reference.Reference), whose record is kept."""
    if is_session(state.path):
        return save_session(state, bm, bh, edit, earlier, current, reference)
    return save_image(state, bm, bh, edit, out_dir, earlier, current, reference)


def _image_history(folder: str) -> list[dict[str, Any]]:
    out = []
    for n in _image_numbers(folder):
        try:
            with open(os.path.join(folder, f"{n:03d}.json"), encoding="utf-8") as fh:
                r = json.load(fh)
        except (OSError, ValueError):
            continue
        if isinstance(r, dict) and isinstance(r.get("basis"), dict):
            out.append({k: r.get(k) for k in ("saved", "basis_source", "region", "region_kind", "basis", "edit")}
                       | {"save": n, "file": os.path.join(folder, f"{n:03d}.json")})
    return out


def find_saved(state: Any, out_dir: str) -> dict[str, Any] | None:
    """What an earlier save left for this input (read-only): the latest, with ``saves`` (the history), or None;
    unreadable leftovers are reported in ``error`` rather than raised (the app opens anyway)."""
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
        saves = _image_history(history_dir(state, out_dir))
        if not saves:
            saves = [{k: rec.get(k) for k in ("saved", "basis_source", "region", "region_kind", "basis", "edit")}
                     | {"save": rec.get("save", 1), "file": sidecar}]
        return {**rec, "sidecar": sidecar, "saves": saves, "latest": True}
    except (LabrigError, OSError, ValueError, KeyError) as err:
        return {"error": f"the saved decision could not be read: {err}"}
