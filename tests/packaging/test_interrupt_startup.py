"""Ctrl-C during start-up (issue 13, item 8): while the commands load, before the rig opens, while each device
opens, after the rig is open but before the session exists, and while a resume opens the rig. Each ends with
exit 130 and a message, no traceback; every device that had opened is closed, no laser is on or held, and no
file is written (a resumed session is left byte for byte as it was)."""

from __future__ import annotations

import contextlib
import hashlib
import io
from pathlib import Path
from unittest import mock

import pytest

from labrig.cli import main
from labrig.drivers.laser_guard import open_guards

RUN = ["run", "polarization-pair", "--rig", "sim", "--no-progress", "-o"]
N_DEVICES = 5  # the simulated rig: analyzer, three lasers, camera


def run(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stderr(out), contextlib.redirect_stdout(out):
        rc = main(argv)
    return rc, out.getvalue()


def _tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


class CtrlCWhileOpening:
    """Stands in for labrig.rig.open_device: opens devices for real, and raises KeyboardInterrupt as device
    number ``at`` (1-based) is opened; records every device opened, and whether it was closed."""

    def __init__(self, at: int) -> None:
        from labrig import rig

        self.real, self.at, self.opened, self.closed = rig.open_device, at, [], []

    def __call__(self, dc, config):
        if len(self.opened) + 1 == self.at:
            raise KeyboardInterrupt
        dev = self.real(dc, config)
        close = dev.close

        def closing() -> None:
            self.closed.append(dc.name)
            close()

        dev.close = closing
        self.opened.append(dc.name)
        return dev


@pytest.mark.parametrize("at", range(1, N_DEVICES + 1))
def test_ctrl_c_while_the_rig_opens(tmp_path: Path, at: int) -> None:
    fake = CtrlCWhileOpening(at)
    with mock.patch("labrig.rig.open_device", fake):
        rc, msg = run([*RUN, str(tmp_path / "s.h5")])
    assert rc == 130 and "Traceback" not in msg, msg
    assert "interrupted (Ctrl-C); no laser is on; no session file was created" in msg, msg
    assert len(fake.opened) == at - 1 and sorted(fake.closed) == sorted(fake.opened)
    assert open_guards() == []
    assert _tree(tmp_path) == {}


@pytest.mark.parametrize("where", ["labrig.ui.cli.build_parser", "labrig.protocols.load_protocol",
                                   "labrig.rig.load_rig", "labrig.protocols.check_against_rig"])
def test_ctrl_c_before_the_rig_opens(tmp_path: Path, where: str) -> None:
    with mock.patch(where, side_effect=KeyboardInterrupt):
        rc, msg = run([*RUN, str(tmp_path / "s.h5")])
    assert rc == 130 and "Traceback" not in msg and "interrupted (Ctrl-C); no laser is on" in msg, msg
    assert _tree(tmp_path) == {}


def test_ctrl_c_after_the_rig_opened_with_a_laser_on_before_the_session(tmp_path: Path) -> None:
    """Ctrl-C with a laser emitting just before the session is created (no step has run; the worst case):
    the laser is off afterwards in the simulated world, the rig closed, and no session file exists."""
    seen = {}

    def laser_on_then_ctrl_c(spec, rig, path, **kw):
        guard = rig.lasers["red"]
        guard.set_power_mw(1.0)
        guard.on()
        seen["world"] = rig.world
        assert rig.world.laser("red").on
        raise KeyboardInterrupt

    with mock.patch("labrig.protocols._run.start_session", laser_on_then_ctrl_c):
        rc, msg = run([*RUN, str(tmp_path / "s.h5")])
    assert rc == 130 and "Traceback" not in msg and "no laser is on" in msg, msg
    assert not seen["world"].laser("red").on
    assert open_guards() == []
    assert _tree(tmp_path) == {}


@pytest.mark.parametrize("at", [1, 3, N_DEVICES])
def test_ctrl_c_while_a_resume_opens_the_rig_leaves_the_session_as_it_was(tmp_path: Path, at: int) -> None:
    from labrig.protocols import load_protocol, start_session
    from labrig.rig import open_rig

    path = tmp_path / "s.h5"
    with open_rig("sim") as rig:
        start_session(load_protocol("polarization-pair"), rig, path).close()
    before = _tree(tmp_path)
    fake = CtrlCWhileOpening(at)
    with mock.patch("labrig.rig.open_device", fake):
        rc, msg = run(["resume", str(path), "--no-progress"])
    assert rc == 130 and "Traceback" not in msg and "no laser is on" in msg, msg
    assert f"{path} keeps every capture committed before" in msg and f"labrig resume {path}" in msg, msg
    assert sorted(fake.closed) == sorted(fake.opened) and open_guards() == []
    assert _tree(tmp_path) == before


def test_ctrl_c_while_the_finished_session_closes_keeps_it_and_resume_completes_it(tmp_path: Path) -> None:
    """After the last step, outside the runner's own handler: the session is folded together at close; Ctrl-C
    there says what the file keeps, and a resume consolidates it with every capture, none taken again."""
    import labrig.archive.store_hdf5 as store

    path = tmp_path / "s.h5"
    with mock.patch.object(store.Hdf5Store, "_consolidate", side_effect=KeyboardInterrupt):
        rc, msg = run([*RUN, str(path)])
    assert rc == 130 and "Traceback" not in msg and f"{path} keeps every capture committed before" in msg, msg
    assert open_guards() == []
    rc, msg = run(["resume", str(path), "--no-progress"])
    assert rc == 0 and "complete, 6 captures" in msg, msg
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]
