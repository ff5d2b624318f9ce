"""A step type is declared once: the parser, the dry run and the runner take its fields, checks, cost and
run from the declaration alone."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import ClassVar

import pytest

from labrig.errors import ConfigError
from labrig.protocols import dry_run, parse_protocol
from labrig.protocols._step import STEP_TYPES, Invalid, Step, register

TEXT = """[protocol]
name = "t"

[[step]]
type = "wait_a_bit"
seconds = 3
"""


@pytest.fixture
def wait_a_bit() -> Iterator[type[Step]]:
    @register
    @dataclasses.dataclass(frozen=True, kw_only=True)
    class WaitABit(Step):
        type_name: ClassVar[str] = "wait_a_bit"
        seconds: float
        frames: int = 0
        note: str = "none"
        spots: tuple[tuple[float, float], ...] = ((1.0, 2.0),)

        def check(self) -> None:
            if self.seconds > 60:
                raise Invalid("seconds must be at most 60", "seconds")

        def estimate(self) -> tuple[int, float]:
            return self.frames, 2.0 * self.seconds

    try:
        yield WaitABit
    finally:
        del STEP_TYPES["wait_a_bit"]


def test_the_schema_comes_from_the_dataclass(wait_a_bit: type[Step]) -> None:
    schema = {f.name: (f.type_name, f.required, f.default) for f in wait_a_bit.schema}
    assert schema == {"seconds": ("number", True, None), "frames": ("int", False, 0), "note": ("str", False, "none"),
                      "spots": ("list", False, [[1.0, 2.0]])}
    assert not wait_a_bit.names_sample()


def test_a_declared_type_parses_plans_and_keeps_values_as_written(wait_a_bit: type[Step]) -> None:
    spec = parse_protocol(TEXT.replace("seconds = 3", "seconds = 3\nspots = [[0, 1], [2, 3]]"), "t.toml")
    (st,) = spec.steps
    assert st.id == "wait_a_bit" and st.type == "wait_a_bit" and isinstance(st.step, wait_a_bit)
    assert st.params == {"seconds": 3, "frames": 0, "note": "none", "spots": [[0, 1], [2, 3]]}
    assert st.step.spots == ((0, 1), (2, 3))  # type: ignore[attr-defined]  # stored immutable
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.step.seconds = 4  # type: ignore[attr-defined, misc]
    lines, frames, seconds = dry_run(spec)
    assert (frames, seconds) == (0, 6.0) and "seconds=3, frames=0, note=none, spots=[[0, 1], [2, 3]]" in lines[0]


@pytest.mark.parametrize(("old", "new", "line", "words"), [
    ("seconds = 3", "seconds = 61", 6, "step 1: seconds must be at most 60"),
    ("seconds = 3", 'seconds = "3"', 6, "seconds = '3' must be a number"),
    ("seconds = 3", "seconds = nan", 6, "seconds = nan must be a finite number"),
    ("seconds = 3", "secnds = 3", 6, "has no field 'secnds'; did you mean 'seconds'?"),
    ("seconds = 3", "frames = 2", 4, "wait_a_bit needs seconds = ..."),
])
def test_its_checks_name_the_line(wait_a_bit: type[Step], old: str, new: str, line: int, words: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_protocol(TEXT.replace(old, new), "t.toml")
    assert exc.value.line == line and words in str(exc.value), str(exc.value)


def test_a_type_is_declared_only_once() -> None:
    with pytest.raises(TypeError, match="declared twice"):
        @register
        @dataclasses.dataclass(frozen=True, kw_only=True)
        class Psf2(Step):
            type_name: ClassVar[str] = "psf"
    assert STEP_TYPES["psf"].__name__ == "Psf"


def test_the_shipped_types_are_declared() -> None:
    assert sorted(STEP_TYPES) == ["change_sample", "dark", "pair", "polarizer_calibration", "pressed_pair", "psf",
                                  "white"]
    assert {t for t, c in STEP_TYPES.items() if c.names_sample()} == {
        "change_sample", "pair", "pressed_pair", "psf", "white", "polarizer_calibration"}
