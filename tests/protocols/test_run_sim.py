"""Protocols run on the simulated rig against known truth: calibration, reuse, pause, abort, resume."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _labrig_testing.sessions import session_digest

from labrig.errors import DeviceError
from labrig.protocols import Runner, WorldOperator, dry_run, load_protocol, parse_protocol, resume_protocol
from labrig.protocols._run import _operator_for, start_session
from labrig.rig import load_rig, open_rig

SMALL = """[protocol]
name = "small"

[[step]]
type = "polarizer_calibration"
sample = "phantom_0.5"
step_deg = 15

[[step]]
type = "white"

[[series]]
samples = ["phantom_0.5", "phantom_0.05"]
steps = [
  { type = "change_sample" },
  { type = "pair" },
  { type = "psf", lines = ["red", "green"], power_mw = 2.0, max_frames = 4 },
]
"""


def _run(spec, path=None, *, operator=None, pause_after=None, memory=True):
    rig = open_rig(load_rig("sim"), session_kind=spec.session_kind)
    try:
        session = start_session(spec, rig, path, operator_name="tester", memory=memory)
        op = operator or _operator_for(rig, None, spec)
        runner = Runner(spec, rig, session, op, handle_sigint=False)
        if pause_after is not None:
            orig = runner.ctx.archive
            count = {"n": 0}

            def archive(*a, **k):
                name = orig(*a, **k)
                count["n"] += 1
                if count["n"] == pause_after:
                    runner.request_pause()
                    runner._safe_point()
                return name

            runner.ctx.archive = archive  # type: ignore[method-assign]
        status = runner.run()
        lasers = {line: rig.world.laser(line).on for line in rig.config.lines}
        return session, status, lasers, rig.world
    finally:
        rig.close()


def test_polarizer_calibration_finds_the_true_parallel_angle() -> None:
    spec = load_protocol("polarizer-calibration")
    session, status, lasers, world = _run(spec)
    assert status == "complete"
    cal = session.calibration("polarizer")
    truth = world.config.analyzer.offset_deg % 180
    err = (cal["parallel_deg"] - truth + 90) % 180 - 90
    assert abs(err) < max(3 * cal["parallel_sigma_deg"], 0.05), (cal, truth)
    assert cal["parallel_sigma_deg"] < 2.0
    assert (cal["crossed_deg"] - cal["parallel_deg"]) % 180 == pytest.approx(90)


def test_small_series_complete_with_reuse_and_lasers_off() -> None:
    spec = parse_protocol(SMALL, "small.toml")
    session, status, lasers, _ = _run(spec)
    assert status == "complete"
    assert not any(lasers.values())
    assert session.verify() == []
    stats = session.calibration("run_stats")
    assert stats["darks_reused"] > 0, "darks of equal exposure and gain must be reused"
    assert stats["bracket_frames"] < stats["bracket_frames_max"]
    psf = session.captures(kind="psf")
    assert len(psf) == 4
    for c in psf:
        pf = c.per_frame
        assert np.all(pf["laser_on"]) and len(set(pf["laser_line"])) == 1
        assert np.all(np.diff(pf["exposure_s"]) > 0)  # a bracket, shortest first
        # the shortest exposure leaves the spot's centre unsaturated
        assert int(c.frames[0].max()) < int(pf["white_level"][0])
    pairs = session.captures(kind="pair")
    assert [c.sample for c in pairs] == ["phantom_0.5", "phantom_0.05"]
    for c in pairs:
        assert c.frames.max() < c.per_frame["white_level"][0]  # exposure chosen so nothing saturates
    _, frames, _ = dry_run(spec)
    assert stats["frames_archived"] <= frames


def test_pause_then_abort_keeps_captures_and_lasers_off() -> None:
    spec = parse_protocol(SMALL, "small.toml")
    session, status, lasers, _ = _run(spec, pause_after=6, operator=None)
    assert status == "aborted"
    assert not any(lasers.values())
    assert len(session.captures()) == 6
    failed = [s for s in session.steps if s.status == "failed"]
    assert len(failed) == 1 and "aborted by the operator" in failed[0].reason


def test_resume_equals_an_uninterrupted_session(tmp_path: Path) -> None:
    spec = parse_protocol(SMALL, "small.toml")
    whole, status, _, _ = _run(spec, tmp_path / "whole.h5", memory=False)
    assert status == "complete"
    part, status, _, _ = _run(spec, tmp_path / "part.h5", memory=False, pause_after=7)
    assert status == "aborted"
    part.close()
    resumed = resume_protocol(tmp_path / "part.h5", progress=False, handle_sigint=False)
    assert resumed.status == "complete"
    assert session_digest(resumed) == session_digest(whole)
    resumed.close()
    whole.close()


def test_subject_protocol_uses_the_lower_cap_and_budget() -> None:
    spec = load_protocol("subject-calibration")
    text = spec.text.replace("budget_mj = 60.0", "budget_mj = 0.01").replace("power_mw = 0.5", "power_mw = 0.5")
    tight = parse_protocol(text, "tight.toml")
    session, status, lasers, _ = _run(tight)
    assert status == "complete"
    skipped = [s for s in session.steps if s.status == "skipped"]
    assert skipped and all("budget" in s.reason for s in skipped)
    assert not any(lasers.values())
    over = parse_protocol(spec.text.replace("power_mw = 0.5", "power_mw = 3.0"), "over.toml")
    session, status, lasers, _ = _run(over)
    skipped = [s for s in session.steps if s.status == "skipped"]
    assert skipped and all("cap" in s.reason or "exceeds" in s.reason for s in skipped), [s.reason for s in skipped]
    assert not session.captures(kind="psf")


def test_unrecoverable_device_fault_aborts_with_reason_and_keeps_captures() -> None:
    spec = parse_protocol(SMALL, "small.toml")
    rig = open_rig(load_rig("sim"))
    try:
        session = start_session(spec, rig, None, operator_name="t", memory=True)
        runner = Runner(spec, rig, session, WorldOperator(rig.world), handle_sigint=False)
        cam = rig.camera
        real = cam.capture
        calls = {"n": 0}

        def failing():
            calls["n"] += 1
            if calls["n"] > 30:
                raise DeviceError("sensor fault", device="camera")
            return real()

        cam.capture = failing  # type: ignore[method-assign]
        with pytest.raises(DeviceError):
            runner.run()
        assert session.status == "aborted" and "sensor fault" in (session.status_reason or "")
        assert len(session.captures()) > 0
        assert not any(rig.world.laser(line).on for line in rig.config.lines)
    finally:
        rig.close()
