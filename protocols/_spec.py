"""Protocol files (TOML): parsing and validation before any device moves.

A protocol is a list of steps. Steps are written one by one (``[[step]]``) or for each sample of a series
(``[[series]]`` with ``samples`` and a list of ``steps``), which expands into one step per sample::

    [protocol]
    name = "phantom-series"
    session_kind = "phantom"          # or "subject": lower laser caps, a pseudonymous code, a budget

    [[step]]
    type = "polarizer_calibration"
    sample = "white"

    [[series]]
    samples = ["phantom-0.5", "phantom-0.2"]
    steps = [
      { type = "change_sample" },
      { type = "pair", repeats = 2 },
      { type = "psf", lines = ["red", "green", "blue"], power_mw = 2.0 },
    ]

Every problem is reported with the file, the line and the fix (:class:`labrig.errors.ConfigError`).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labrig._toml import Lines, loads, read_named, shipped_names, unknown_key
from labrig.errors import ConfigError

#: step type -> {field: (python type(s), default)}; a default of ... means required.
STEP_FIELDS: dict[str, dict[str, tuple[Any, Any]]] = {
    "change_sample": {"sample": (str, ...), "prompt": (str, "")},
    "polarizer_calibration": {
        "sample": (str, "white"), "start_deg": ((int, float), 0.0), "stop_deg": ((int, float), 180.0),
        "step_deg": ((int, float), 10.0), "exposure_s": ((int, float), 0.02), "gain": ((int, float), 1.0),
    },
    "dark": {
        "exposure_s": (list, ...), "gain": ((int, float), 1.0), "frames": (int, 2),
        "max_age_s": ((int, float), 1800.0),
    },
    "white": {
        "sample": (str, "white"), "frames": (int, 2), "gain": ((int, float), 1.0),
        "max_age_s": ((int, float), 3600.0), "target_fraction": ((int, float), 0.6),
    },
    "pair": {
        "sample": (str, ...), "repeats": (int, 1), "gain": ((int, float), 1.0),
        "target_fraction": ((int, float), 0.7), "start_exposure_s": ((int, float), 0.01),
        "roi": (list, []),
    },
    "psf": {
        "sample": (str, ...), "lines": (list, ...), "power_mw": ((int, float), 2.0), "gain": ((int, float), 1.0),
        "start_exposure_s": ((int, float), 1e-3), "factor": ((int, float), 4.0),
        "max_exposure_s": ((int, float), 2.0), "max_frames": (int, 8), "repeats": (int, 1),
        "positions_mm": (list, [[0.0, 0.0]]), "dark_max_age_s": ((int, float), 1800.0),
    },
}
#: step fields that name a sample (filled in by a series).
SAMPLE_STEPS = {"change_sample", "pair", "psf", "white", "polarizer_calibration"}
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:\-]{0,63}$")
_CODE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{1,15}$")


@dataclass(frozen=True)
class StepSpec:
    id: str
    type: str
    params: dict[str, Any]
    line: int | None = None

    @property
    def sample(self) -> str | None:
        s = self.params.get("sample")
        return None if s is None else str(s)


@dataclass(frozen=True)
class SampleSpec:
    id: str
    kind: str  # phantom | subject | reference
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ProtocolSpec:
    name: str
    description: str
    session_kind: str
    steps: tuple[StepSpec, ...]
    samples: dict[str, SampleSpec]
    text: str
    source: str
    budget_mj: float | None = None  # subject sessions: laser energy budget for the whole session
    subject_code: str | None = None

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()


def shipped_protocols() -> list[str]:
    return shipped_names("labrig.protocols", "shipped")


def protocol_text(spec: str | Path) -> tuple[str, str]:
    return read_named(spec, package="labrig.protocols", folder="shipped", what="protocol", option="PROTOCOL")


def load_protocol(spec: str | Path) -> ProtocolSpec:
    text, source = protocol_text(spec)
    return parse_protocol(text, source)


def _check_fields(stype: str, table: dict[str, Any], fail: Any, where: str, line: int | None,
                  lines: Lines) -> dict[str, Any]:
    if stype not in STEP_FIELDS:
        raise fail(f"{where}: unknown step type {stype!r}; use one of {sorted(STEP_FIELDS)}", line)
    fields = STEP_FIELDS[stype]
    params: dict[str, Any] = {}
    for key in table:
        if key in ("type", "id"):
            continue
        if key not in fields:
            msg = unknown_key({key: None}, fields, f"{where}: {stype}", noun="field")
            raise fail(str(msg), lines.key_after(line, key))
    for key, (typ, default) in fields.items():
        if key in table:
            val = table[key]
            if isinstance(val, bool) or not isinstance(val, typ):
                tname = typ.__name__ if isinstance(typ, type) else "number"
                raise fail(f"{where}: {key} = {val!r} must be a {tname}", lines.key_after(line, key))
            params[key] = val
        elif default is ...:
            raise fail(f"{where}: {stype} needs {key} = ...", line)
        else:
            params[key] = default
    # value checks
    kline = lambda k: lines.key_after(line, k)  # noqa: E731
    for key, val in params.items():
        nums = val if isinstance(val, list) else [val]
        flat = [x for v in nums for x in (v if isinstance(v, list) else [v])]
        if any(isinstance(x, float) and not math.isfinite(x) for x in flat):
            raise fail(f"{where}: {key} = {val!r} must be a finite number", kline(key))
    for key in ("repeats", "frames", "max_frames"):
        if key in params and params[key] < 1:
            raise fail(f"{where}: {key} = {params[key]} must be at least 1", kline(key))
    for key in ("gain", "power_mw", "factor", "start_exposure_s", "max_exposure_s", "exposure_s", "step_deg"):
        if key in params and isinstance(params[key], int | float) and params[key] <= 0:
            raise fail(f"{where}: {key} = {params[key]} must be positive", kline(key))
    if "target_fraction" in params and not (0.05 <= params["target_fraction"] <= 0.95):
        raise fail(f"{where}: target_fraction must be within 0.05..0.95", kline("target_fraction"))
    if stype == "dark":
        exp = params["exposure_s"]
        if not exp or not all(isinstance(e, int | float) and e > 0 for e in exp):
            raise fail(f"{where}: exposure_s must be a list of positive exposure times in seconds",
                       kline("exposure_s"))
    if stype == "psf":
        if params["factor"] <= 1.5:
            raise fail(f"{where}: factor = {params['factor']} must exceed 1.5 (the bracket ratio)", kline("factor"))
        if params["max_exposure_s"] < params["start_exposure_s"]:
            raise fail(f"{where}: max_exposure_s is below start_exposure_s", kline("max_exposure_s"))
        if not params["lines"] or not all(isinstance(x, str) for x in params["lines"]):
            raise fail(f"{where}: lines must list laser line names (as in the rig file)", kline("lines"))
        pos = params["positions_mm"]
        if not pos or not all(isinstance(p, list) and len(p) == 2 and all(isinstance(c, int | float) for c in p)
                              for p in pos):
            raise fail(f"{where}: positions_mm must be a list of [x, y] spot positions in mm",
                       kline("positions_mm"))
    if stype == "polarizer_calibration":
        span = params["stop_deg"] - params["start_deg"]
        if span < 90 or span / params["step_deg"] < 6:
            raise fail(f"{where}: the sweep must span at least 90 degrees in at least 6 steps to fit Malus's law",
                       kline("stop_deg"))
    if stype == "pair" and params["roi"]:
        roi = params["roi"]
        if len(roi) != 4 or not all(isinstance(v, int) and v >= 0 for v in roi) or roi[2] <= roi[0] \
                or roi[3] <= roi[1]:
            raise fail(f"{where}: roi must be [x0, y0, x1, y1] in pixels with x1 > x0 and y1 > y0", kline("roi"))
    return params


def parse_protocol(text: str, source: str = "<protocol>") -> ProtocolSpec:
    """Validate a protocol file; raise ConfigError naming the line and the fix."""

    def fail(msg: str, line: int | None = None) -> ConfigError:
        return ConfigError(msg, source=source, line=line)

    doc = loads(text, source)
    lines = Lines(text)
    unknown = set(doc) - {"protocol", "step", "series", "samples", "subject"}
    if unknown:
        k = sorted(unknown)[0]
        raise fail(f"unknown table {k!r}; allowed: [protocol], [[step]], [[series]], [samples.ID], [subject]",
                   lines.nth(rf"^\s*\[+\s*{re.escape(k)}", 0))
    head = doc.get("protocol")
    if not isinstance(head, dict) or "name" not in head:
        raise fail("missing [protocol] table with name = \"...\"", lines.nth(r"^\s*\[protocol\]", 0))
    hline = lines.nth(r"^\s*\[protocol\]", 0)
    if (msg := unknown_key(head, ("name", "description", "session_kind"), "[protocol]")) is not None:
        raise fail(msg, lines.key_after(hline, sorted(set(head) - {"name", "description", "session_kind"})[0]))
    kind = head.get("session_kind", "phantom")
    if kind not in ("phantom", "subject"):
        raise fail(f"session_kind = {kind!r}; use \"phantom\" or \"subject\"", lines.nth(r"session_kind", 0))

    samples: dict[str, SampleSpec] = {}
    for sid, attrs in doc.get("samples", {}).items():
        if not isinstance(attrs, dict):
            raise fail(f"samples.{sid} must be a table", lines.nth(rf"\[samples\.{re.escape(sid)}\]", 0))
        skind = attrs.get("kind", "phantom")
        if skind not in ("phantom", "subject", "reference"):
            raise fail(f"samples.{sid}: kind = {skind!r}; use phantom, subject or reference",
                       lines.nth(rf"\[samples\.{re.escape(sid)}\]", 0))
        samples[sid] = SampleSpec(sid, skind, {k: v for k, v in attrs.items() if k != "kind"})

    budget = None
    code = None
    subj = doc.get("subject")
    if kind == "subject":
        sline = lines.nth(r"^\s*\[subject\]", 0)
        if not isinstance(subj, dict):
            raise fail("a subject protocol needs a [subject] table with code, sites and budget_mj", None)
        code = subj.get("code")
        if not isinstance(code, str) or not _CODE.match(code):
            raise fail("subject.code must be a pseudonymous code of 2-16 letters, digits, - or _ (never a name)",
                       lines.key_after(sline, "code"))
        forbidden = {"name", "first_name", "surname", "birth", "birthdate", "dob", "date_of_birth", "email",
                     "address", "phone"} & set(subj)
        if forbidden:
            raise fail(f"subject.{sorted(forbidden)[0]}: no names or birth dates in a protocol or archive; "
                       "identify subjects by their pseudonymous code only", lines.key_after(sline, sorted(forbidden)[0]))
        if (msg := unknown_key(subj, ("code", "sites", "budget_mj"), "[subject]")) is not None:
            raise fail(msg, lines.key_after(sline, sorted(set(subj) - {"code", "sites", "budget_mj"})[0]))
        budget = subj.get("budget_mj")
        if not isinstance(budget, int | float) or isinstance(budget, bool) or budget <= 0:
            raise fail("subject.budget_mj must be a positive laser energy budget for the session (mJ)",
                       lines.key_after(sline, "budget_mj"))
        sites = subj.get("sites")
        if not isinstance(sites, list) or not sites or not all(isinstance(s, str) and _CODE.match(s) for s in sites):
            raise fail("subject.sites must list skin sites (short names like forearm, cheek)",
                       lines.key_after(sline, "sites"))
        for site in sites:
            sid = f"{code}-{site}"
            samples.setdefault(sid, SampleSpec(sid, "subject", {"code": code, "site": site}))
    elif subj is not None:
        raise fail("[subject] only belongs in a protocol with session_kind = \"subject\"",
                   lines.nth(r"^\s*\[subject\]", 0))

    steps: list[StepSpec] = []
    used_ids: set[str] = set()

    def add(stype: Any, table: dict[str, Any], where: str, line: int | None, sample: str | None) -> None:
        if not isinstance(stype, str):
            raise fail(f"{where}: every step needs type = \"...\" (one of {sorted(STEP_FIELDS)})", line)
        table = dict(table)
        if sample is not None and stype in SAMPLE_STEPS:
            table.setdefault("sample", sample)
        params = _check_fields(stype, table, fail, where, line, lines)
        sid = table.get("id") or ":".join(x for x in (params.get("sample"), stype) if x)
        base, n = sid, 2
        while sid in used_ids:
            sid, n = f"{base}#{n}", n + 1
        if not _ID.match(sid):
            raise fail(f"{where}: id {sid!r} must be letters, digits and . _ - : (at most 64)", line)
        used_ids.add(sid)
        s = params.get("sample")
        if s is not None and s not in samples:
            # Samples not named as subject sites are references (white, dark, a calibration phantom) in a
            # subject session, phantoms otherwise.
            samples[s] = SampleSpec(s, "reference" if s in ("white", "dark") or kind == "subject" else "phantom", {})
        steps.append(StepSpec(sid, stype, params, line))

    raw_steps = doc.get("step", [])
    raw_series = doc.get("series", [])
    if not isinstance(raw_steps, list) or not isinstance(raw_series, list):
        raise fail("write steps as [[step]] and series as [[series]] (arrays of tables)")
    # Keep the file's order between [[step]] and [[series]] blocks.
    blocks: list[tuple[int, str, int, dict[str, Any]]] = []
    for i, t in enumerate(raw_steps):
        blocks.append((lines.nth(r"^\s*\[\[step\]\]", i) or 0, "step", i, t))
    for i, t in enumerate(raw_series):
        blocks.append((lines.nth(r"^\s*\[\[series\]\]", i) or 0, "series", i, t))
    blocks.sort(key=lambda b: b[0])
    for line, what, i, table in blocks:
        if what == "step":
            add(table.get("type"), table, f"step {i + 1}", line, None)
            continue
        sample_ids = table.get("samples")
        if sample_ids == "subject-sites" and kind == "subject" and subj is not None:
            sample_ids = [f"{code}-{s}" for s in subj["sites"]]
        if not isinstance(sample_ids, list) or not sample_ids or not all(isinstance(s, str) for s in sample_ids):
            raise fail(f"series {i + 1}: samples must list sample ids (or \"subject-sites\")",
                       lines.key_after(line, "samples"))
        sub = table.get("steps")
        if not isinstance(sub, list) or not sub or not all(isinstance(s, dict) for s in sub):
            raise fail(f"series {i + 1}: steps must be a list of inline tables {{ type = ... }}",
                       lines.key_after(line, "steps"))
        extra = set(table) - {"samples", "steps"}
        if extra:
            raise fail(f"series {i + 1}: unknown key {sorted(extra)[0]!r}; a series has samples and steps",
                       lines.key_after(line, sorted(extra)[0]))
        for sid in sample_ids:
            for j, st in enumerate(sub):
                add(st.get("type"), {k: v for k, v in st.items() if k != "id"}, f"series {i + 1} step {j + 1}",
                    line, sid)
    if not steps:
        raise fail("the protocol has no steps: add [[step]] or [[series]] tables")
    return ProtocolSpec(name=str(head["name"]), description=str(head.get("description", "")),
                        session_kind=kind, steps=tuple(steps), samples=samples, text=text, source=source,
                        budget_mj=None if budget is None else float(budget), subject_code=code)


def check_against_rig(spec: ProtocolSpec, rig: Any) -> None:
    """Validate every step against the rig file before anything moves (the dry run does it too): laser lines
    the rig has, laser powers within the line's cap for the session kind (phantom or subject). Raises
    ConfigError naming the protocol file, the step's line and the fix."""
    for st in spec.steps:
        if st.type != "psf":
            continue
        where = f"step {st.id}"
        for line in st.params["lines"]:
            ll = rig.lines.get(line)
            if ll is None:
                raise ConfigError(f"{where}: the rig has no laser line {line!r} (it has {sorted(rig.lines)}); edit "
                                  "the step's lines", source=spec.source, line=st.line)
            cap = ll.cap_mw(spec.session_kind)
            if st.params["power_mw"] > cap:
                raise ConfigError(f"{where}: power_mw = {st.params['power_mw']:g} exceeds the {spec.session_kind} "
                                  f"cap of line {line} ({cap:g} mW in {rig.source}); lower power_mw, or raise "
                                  f"max_mw_{spec.session_kind} in the rig file only if your safety assessment "
                                  "allows it", source=spec.source, line=st.line)
