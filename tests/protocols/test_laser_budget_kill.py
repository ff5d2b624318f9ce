"""The laser energy budget survives a kill while a laser is on (issue 13, item 2).

The energy of every shot is committed to the session before the laser fires, so that the recorded total is
never below what was delivered: a child process (helpers/laser_kill_child.py) runs a subject protocol on the
small simulated rig, keeps a ledger of the energy it delivers (written before each shot) and SIGKILLs itself
in the middle of a chosen shot. The session on disk must then record at least the ledger's total; the
resumed run starts from that total, so over the kill and the resume the subject never gets more than the
budget, and a resumed run that would exceed it stops the step instead.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _labrig_testing.sessions import write_small_world

from labrig.session import open_session

pytestmark = pytest.mark.slow

CHILD = Path(__file__).parent / "helpers" / "laser_kill_child.py"
SIM_RIG = Path(__file__).resolve().parents[2] / "labrig" / "rigs" / "sim.toml"

PROTOCOL = """[protocol]
name = "kill-subject"
description = "A small subject calibration for the laser-budget kill test."
session_kind = "subject"

[subject]
code = "S900"
sites = ["forearm"]
budget_mj = {budget}

[[step]]
type = "white"
sample = "white"

[[series]]
samples = "subject-sites"
steps = [
  {{ type = "change_sample" }},
  {{ type = "psf", lines = ["red"], power_mw = 0.5, repeats = 2, max_frames = 4 }},
]
"""


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("laser-kill")
    world = write_small_world(folder)
    text = SIM_RIG.read_text(encoding="utf-8")
    text = text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    text = text.replace("pixel_mm = 0.05", "pixel_mm = 0.1")
    path = folder / "rig.toml"
    path.write_text(text, encoding="utf-8")
    return path


def child(rig: Path, proto: Path, session: Path, ledger: Path, kill_at: int, resume: bool = False) -> int:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    argv = [sys.executable, str(CHILD), str(rig), str(proto), str(session), str(ledger), str(kill_at)]
    done = subprocess.run(argv + (["resume"] if resume else []), env=env, capture_output=True, text=True,
                          timeout=300)
    assert "Traceback" not in done.stderr, done.stderr
    return done.returncode


def delivered(ledger: Path) -> float:
    return sum(float(x) for x in ledger.read_text().split()) if ledger.exists() else 0.0


def recorded(session: Path) -> float:
    with open_session(session) as s:
        cal = s.calibration("laser_energy")
    return 0.0 if cal is None else float(cal["mj"])


def protocol(folder: Path, budget: float) -> Path:
    p = folder / f"kill-subject-{budget:g}.toml"
    p.write_text(PROTOCOL.format(budget=budget), encoding="utf-8")
    return p


def test_recorded_energy_never_below_delivered_after_a_kill_with_the_laser_on(rig, tmp_path):
    proto = protocol(tmp_path, 60.0)
    ref_ledger = tmp_path / "ref.ledger"
    assert child(rig, proto, tmp_path / "ref.h5", ref_ledger, 0) == 0
    shots = len(ref_ledger.read_text().split())
    assert shots >= 4 and recorded(tmp_path / "ref.h5") == pytest.approx(delivered(ref_ledger))
    for kill_at in sorted({1, 2, shots // 2 + 1, shots}):
        session, ledger = tmp_path / f"k{kill_at}.h5", tmp_path / f"k{kill_at}.ledger"
        assert child(rig, proto, session, ledger, kill_at) == -9
        assert recorded(session) >= delivered(ledger) - 1e-12, (kill_at, recorded(session), delivered(ledger))
        assert child(rig, proto, session, ledger, 0, resume=True) == 0
        # the killed shot and the retaken step are both counted
        assert recorded(session) >= delivered(ledger) - 1e-12
        assert delivered(ledger) > delivered(ref_ledger)


def test_a_resumed_run_stops_on_the_budget_it_restored(rig, tmp_path):
    ref_ledger = tmp_path / "ref.ledger"
    assert child(rig, protocol(tmp_path, 60.0), tmp_path / "ref.h5", ref_ledger, 0) == 0
    need = delivered(ref_ledger)
    budget = round(1.25 * need, 6)  # enough for the run, not for the run and a retaken PSF step
    proto = protocol(tmp_path, budget)
    session, ledger = tmp_path / "b.h5", tmp_path / "b.ledger"
    shots = len(ref_ledger.read_text().split())
    assert child(rig, proto, session, ledger, shots) == -9  # killed in the last shot
    assert child(rig, proto, session, ledger, 0, resume=True) == 3  # complete, with the PSF step skipped
    assert delivered(ledger) <= budget + 1e-9
    with open_session(session) as s:
        psf = [r for r in s.steps if r.id.endswith(":psf")]
        assert psf and psf[-1].status == "skipped" and "budget" in (psf[-1].reason or "")
