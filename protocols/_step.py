"""How a step type is declared: one frozen dataclass per type, registered once under its TOML name.

A declaration carries everything about its step: its fields (names, TOML types and defaults, from the
dataclass itself), its checks (:meth:`Step.check`, and :meth:`Step.check_rig` against the rig file), what
it will cost (:meth:`Step.estimate`) and what it does (:meth:`Step.run`). The protocol parser, the runner
and the dry run read them from :data:`STEP_TYPES`; nothing else lists step types or their fields (the way
pymmcore-plus and useq declare their events as typed models).

A field's annotation gives its TOML type: ``str``; ``int``; ``float`` (an int or a float, kept as written);
``tuple[...]`` (a TOML array, stored as nested tuples and given back as lists). A field without a default
is required. A declaration's checks raise :class:`Invalid` naming the field; the parser turns that into a
:class:`~labrig.errors.ConfigError` with the file, the field's line and the fix.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from labrig._toml import unknown_key

if TYPE_CHECKING:
    from labrig.protocols._context import Context
    from labrig.protocols._limits import DeviceLimits, Range
    from labrig.rig import RigConfig

S = TypeVar("S", bound="type[Step]")


class Invalid(Exception):
    """A step's value is wrong: ``message`` says what and how to fix it; ``key`` is the field it is about
    (its line is reported), or None for the step as a whole (the step's line)."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.key = key


@dataclass(frozen=True)
class Field:
    """One field of a step type as a protocol file writes it."""

    name: str
    toml: type | tuple[type, ...]  # what isinstance must accept (bools never count as numbers)
    required: bool
    default: Any  # as a protocol file would write it (lists, not tuples)

    @property
    def type_name(self) -> str:
        return self.toml.__name__ if isinstance(self.toml, type) else "number"


def _toml_type(hint: Any) -> type | tuple[type, ...]:
    if hint is float:
        return (int, float)
    if hint in (int, str):
        return typing.cast(type, hint)
    if typing.get_origin(hint) is tuple:
        return list
    raise TypeError(f"a step field must be str, int, float or tuple[...], not {hint!r}")


def frozen(value: Any) -> Any:
    """A TOML value as a step stores it: lists (at any depth) become tuples."""
    return tuple(frozen(v) for v in value) if isinstance(value, list | tuple) else value


def plain(value: Any) -> Any:
    """A stored value as the protocol file wrote it: tuples (at any depth) become lists."""
    return [plain(v) for v in value] if isinstance(value, tuple) else value


@dataclass(frozen=True, kw_only=True)
class Step:
    """The base of every step declaration (see the module's docstring)."""

    type_name: ClassVar[str]
    schema: ClassVar[tuple[Field, ...]]

    # -- the declaration's own parts ----------------------------------------------------------------
    def check(self) -> None:
        """Checks of the values beyond their types (ranges, relations); raise :class:`Invalid`."""

    def check_rig(self, rig: RigConfig, session_kind: str) -> None:
        """Checks against the rig file before anything moves (lines, caps); raise :class:`Invalid`."""

    def check_devices(self, limits: DeviceLimits) -> None:
        """Checks against the devices' own limits where they are known (camera exposure and gain range,
        laser power range); raise :class:`Invalid`. Only requests the step makes as written are checked:
        where a step clips a value to the camera's range (a metering start, a bracket's cap), it is not."""

    def estimate(self) -> tuple[int, float]:
        """Archived frames (upper bound) and seconds the step is expected to take."""
        raise NotImplementedError

    def run(self, ctx: Context) -> None:
        """Take the step's captures into ``ctx.session``."""
        raise NotImplementedError

    # -- shared ---------------------------------------------------------------------------------------
    @property
    def params(self) -> dict[str, Any]:
        """Every field (defaults filled in) in declaration order, as a protocol file writes them."""
        return {f.name: plain(getattr(self, f.name)) for f in self.schema}

    @classmethod
    def names_sample(cls) -> bool:
        """Whether the step names a sample (a series fills it in)."""
        return any(f.name == "sample" for f in cls.schema)

    @classmethod
    def from_table(cls, table: dict[str, Any]) -> Step:
        """The step a protocol's table (without ``type`` and ``id``) declares; raise :class:`Invalid`."""
        names = [f.name for f in cls.schema]
        for key in table:
            if key not in names:
                raise Invalid(str(unknown_key({key: None}, names, cls.type_name, noun="field")), key)
        values: dict[str, Any] = {}
        for f in cls.schema:
            if f.name in table:
                val = table[f.name]
                if isinstance(val, bool) or not isinstance(val, f.toml):
                    raise Invalid(f"{f.name} = {val!r} must be a {f.type_name}", f.name)
                values[f.name] = val
            elif f.required:
                raise Invalid(f"{cls.type_name} needs {f.name} = ...")
            else:
                values[f.name] = f.default
        for key, val in values.items():  # one level of nesting: positions [[x, y], ...]
            flat = [x for v in (val if isinstance(val, list) else [val])
                    for x in (v if isinstance(v, list) else [v])]
            if any(isinstance(x, float) and not math.isfinite(x) for x in flat):
                raise Invalid(f"{key} = {val!r} must be a finite number", key)
        step = cls(**{k: frozen(v) for k, v in values.items()})
        step.check()
        return step

    # -- helpers for check() ------------------------------------------------------------------------
    def at_least_one(self, *names: str) -> None:
        for name in names:
            if getattr(self, name) < 1:
                raise Invalid(f"{name} = {getattr(self, name)} must be at least 1", name)

    def within(self, name: str, value: float, limit: Range | None, what: str, unit: str = "") -> None:
        """``value`` of field ``name`` inside a device's range ``limit`` (None: unknown, not checked)."""
        if limit is not None and not limit.holds(value):
            raise Invalid(f"{name} = {value:g}{unit} is outside the range of {what} ({limit.lo:g}..{limit.hi:g}{unit}, "
                          f"{limit.by}); choose a value within it", name)

    def positive(self, *names: str) -> None:
        for name in names:
            if getattr(self, name) <= 0:
                raise Invalid(f"{name} = {getattr(self, name)} must be positive", name)


#: step type (as a protocol file names it) -> its declaration
STEP_TYPES: dict[str, type[Step]] = {}


def register(cls: S) -> S:
    """Record a step declaration (a frozen, keyword-only dataclass subclassing Step) under its type_name."""
    if not (dataclasses.is_dataclass(cls) and issubclass(cls, Step)):
        raise TypeError(f"{cls!r} must be a dataclass subclassing Step")
    if cls.type_name in STEP_TYPES:
        raise TypeError(f"step type {cls.type_name!r} is declared twice")
    hints = typing.get_type_hints(cls)
    cls.schema = tuple(
        Field(f.name, _toml_type(hints[f.name]), f.default is dataclasses.MISSING,
              None if f.default is dataclasses.MISSING else plain(f.default))
        for f in dataclasses.fields(cls))
    STEP_TYPES[cls.type_name] = cls
    return cls
