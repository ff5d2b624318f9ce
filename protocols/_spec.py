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
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labrig._toml import Lines, loads, read_named, schema_version, shipped_names, unknown_key
from labrig.errors import ConfigError
from labrig.protocols._limits import DeviceLimits, stated_limits
from labrig.protocols._step import Invalid, Step
from labrig.protocols._steps import STEP_TYPES  # the registry, once every step type is declared

if TYPE_CHECKING:
    from labrig.rig import RigConfig

_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:\-]{0,63}$")
_CODE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]{1,15}$")


@dataclass(frozen=True)
class StepSpec:
    """One step of a protocol: its id in the session, its declaration (typed fields) and its line."""

    id: str
    step: Step
    line: int | None = None

    @property
    def type(self) -> str:
        return self.step.type_name

    @property
    def params(self) -> dict[str, Any]:
        """The step's fields (defaults filled in), as the protocol file writes them."""
        return self.step.params

    @property
    def sample(self) -> str | None:
        s = getattr(self.step, "sample", None)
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


#: The protocol-file schema this labrig reads (a file declares its own with ``schema = N``).
PROTOCOL_SCHEMA = 1

#: Upgrades of an older schema's parsed document to the next schema: ``{N: f}`` with ``f(doc) -> doc`` taking a
#: schema-N document to schema N + 1. A labrig that renames or changes a protocol key bumps PROTOCOL_SCHEMA and
#: adds the step here, so that the protocol a session stored under an older schema still reads and resumes.
PROTOCOL_MIGRATIONS: dict[int, Any] = {}


def migrate_protocol(doc: dict[str, Any], version: int) -> dict[str, Any]:
    """``doc`` (of schema ``version``) brought to :data:`PROTOCOL_SCHEMA` by the registered upgrades."""
    for v in range(version, PROTOCOL_SCHEMA):
        doc = PROTOCOL_MIGRATIONS[v](doc)
    doc = dict(doc)
    doc.pop("schema", None)
    return doc


def load_protocol(spec: str | Path) -> ProtocolSpec:
    text, source = protocol_text(spec)
    return parse_protocol(text, source)


def _declare(stype: str, table: dict[str, Any], fail: Any, where: str, line: int | None, lines: Lines) -> Step:
    """The step a table declares, by its type's declaration; a problem names the field's line."""
    if stype not in STEP_TYPES:
        raise fail(f"{where}: unknown step type {stype!r}; use one of {sorted(STEP_TYPES)}", line)
    try:
        return STEP_TYPES[stype].from_table({k: v for k, v in table.items() if k not in ("type", "id")})
    except Invalid as err:
        raise fail(f"{where}: {err.message}", line if err.key is None else lines.key_after(line, err.key)) from None


def parse_protocol(text: str, source: str = "<protocol>") -> ProtocolSpec:
    """Validate a protocol file; raise ConfigError naming the line and the fix."""

    def fail(msg: str, line: int | None = None) -> ConfigError:
        return ConfigError(msg, source=source, line=line)

    doc = loads(text, source)
    lines = Lines(text)
    # `schema = N` before any table (labrig._toml.schema_version): a file without it is schema 1.
    version = schema_version(doc, current=PROTOCOL_SCHEMA, what="protocol file", source=source,
                             line=lines.nth(r"^\s*schema\s*=", 0))
    doc = migrate_protocol(doc, version)
    unknown = set(doc) - {"protocol", "step", "series", "samples", "subject", "schema"}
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
            raise fail(f"{where}: every step needs type = \"...\" (one of {sorted(STEP_TYPES)})", line)
        table = dict(table)
        if sample is not None and stype in STEP_TYPES and STEP_TYPES[stype].names_sample():
            table.setdefault("sample", sample)
        step = _declare(stype, table, fail, where, line, lines)
        s = getattr(step, "sample", None)
        sid = table.get("id") or ":".join(x for x in (s, stype) if x)
        base, n = sid, 2
        while sid in used_ids:
            sid, n = f"{base}#{n}", n + 1
        if not _ID.match(sid):
            raise fail(f"{where}: id {sid!r} must be letters, digits and . _ - : (at most 64)", line)
        used_ids.add(sid)
        if s is not None and s not in samples:
            # Samples not named as subject sites are references (white, dark, a calibration phantom) in a
            # subject session, phantoms otherwise.
            samples[s] = SampleSpec(s, "reference" if s in ("white", "dark") or kind == "subject" else "phantom", {})
        steps.append(StepSpec(sid, step, line))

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


def check_against_rig(spec: ProtocolSpec, rig: RigConfig) -> None:
    """Validate every step against the rig file before anything moves (the dry run does it too), by each
    step's own :meth:`~labrig.protocols._step.Step.check_rig` (PSF steps: laser lines the rig has, powers
    within the line's cap for the session kind). Raises ConfigError naming the protocol file, the step's line
    and the fix."""
    for st in spec.steps:
        try:
            st.step.check_rig(rig, spec.session_kind)
        except Invalid as err:
            raise ConfigError(f"step {st.id}: {err.message}", source=spec.source, line=st.line) from None
    check_against_devices(spec, stated_limits(rig))


def check_against_devices(spec: ProtocolSpec, limits: DeviceLimits) -> None:
    """Validate every step against the devices' own limits (:mod:`labrig.protocols._limits`: stated in the
    rig file, or reported by the opened devices) by each step's
    :meth:`~labrig.protocols._step.Step.check_devices`. Raises ConfigError naming the protocol file, the
    step's line and the fix."""
    for st in spec.steps:
        try:
            st.step.check_devices(limits)
        except Invalid as err:
            raise ConfigError(f"step {st.id}: {err.message}", source=spec.source, line=st.line) from None
