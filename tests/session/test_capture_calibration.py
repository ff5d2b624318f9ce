"""A calibration committed with a capture, and a step attempt continued after a kill (issue 13, item 3).

A protocol step commits the state its decisions depend on with each capture, in the capture's own journal
record, so that a kill leaves both or neither; a resume inside the step continues the interrupted attempt:
its captures stay, new ones join it with the same attempt number (a salvage infers supersession from
attempt numbers, so continuing must not start a new one).
"""

from __future__ import annotations

import pytest

from labrig.errors import InputError
from labrig.session import open_session


def test_calibration_committed_with_the_capture_reads_back_after_reopen_and_consolidation(store, mk):
    s = store.new()
    s.begin_step("dark")
    s.set_calibration("resume/dark", {"attempt": 1, "log": "[]"})
    name = s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark",
                         calibration=("resume/dark", {"attempt": 1, "log": '[{"k": "x"}]'}))
    assert name == "0001_dark"
    assert s.calibration("resume/dark") == {"attempt": 1, "log": '[{"k": "x"}]'}
    s = store.reopen(s, "a")
    assert s.calibration("resume/dark") == {"attempt": 1, "log": '[{"k": "x"}]'}
    assert [c.name for c in s.captures()] == ["0001_dark"] and s.verify() == []
    s.close()


def test_calibration_with_a_capture_is_checked_like_set_calibration(store, mk):
    s = store.new()
    s.begin_step("dark")
    with pytest.raises(InputError):
        s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark", calibration=("", {"a": 1}))
    assert s.captures() == [] and s.calibrations() == []
    s.close()


def _killed_with_a_capture(tmp_path, mk):
    path = tmp_path / "k.h5"
    from labrig.session import create_session

    from .conftest import HEADER

    s = create_session(path, **HEADER)
    s.begin_step("dark")
    s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark")
    s.add_capture("dark", mk.frames(1, seed=1), mk.per_frame(1), sample=None, step="dark",
                  calibration=("resume/dark", {"attempt": 1, "log": "two"}))
    s._store._release()  # killed: the process and its descriptors are gone
    return path


def test_a_kill_leaves_the_capture_and_its_calibration_together(tmp_path, mk):
    path = _killed_with_a_capture(tmp_path, mk)
    with open_session(path, "r") as s:
        assert [c.name for c in s.captures()] == ["0001_dark", "0002_dark"]
        assert s.calibration("resume/dark") == {"attempt": 1, "log": "two"}
    # the same kill a moment earlier, in the middle of writing that record: neither is there
    journal = path.with_name(path.name + ".wal") / "journal.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    assert b'"resume/dark"' in lines[-1]
    journal.write_bytes(b"".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    with open_session(path, "a") as s:
        assert [c.name for c in s.captures()] == ["0001_dark"]
        assert s.calibration("resume/dark") is None


def test_continue_attempt_keeps_its_captures_and_attempt_number(store, mk):
    s = store.new()
    s.begin_step("dark")
    s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark")
    s = store.reopen(s, "a")  # as after a kill: the step is still running
    s.begin_step("dark", continue_attempt=True)
    assert s.step("dark").attempts == 1 and s.current_step == "dark"
    s.add_capture("dark", mk.frames(1, seed=1), mk.per_frame(1), sample=None, step="dark")
    s.finish_step("dark", "failed", reason="interrupted")
    s.begin_step("dark", continue_attempt=True)  # a failed attempt continues too
    s.finish_step("dark")
    s = store.reopen(s)
    assert [(c.name, c.attempt, c.superseded) for c in s.captures(superseded=True)] == [
        ("0001_dark", 1, False), ("0002_dark", 1, False)]
    assert s.step("dark").attempts == 1 and s.step("dark").status == "done"
    s.close()


def test_continue_attempt_of_a_step_never_begun_begins_it(store, mk):
    s = store.new()
    s.begin_step("dark", continue_attempt=True)
    assert s.step("dark").attempts == 1
    s.close()
