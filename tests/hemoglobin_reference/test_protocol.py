"""The hemoglobin-reference protocol on the simulated rig (issue 17, item 7): the world's blood volume and glass,
the pressed pair step, a run into a session, and `labrig hemoglobin-reference` on it: within 2 degrees of the
simulated skin's true hemoglobin vector; bad sessions and no blanching are clear errors."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from labrig.cli import main
from labrig.errors import ConfigError, InputError
from labrig.protocols import Runner, WorldOperator, load_protocol, parse_protocol
from labrig.protocols._run import start_session
from labrig.protocols._steps import Pair, PressedPair
from labrig.rig import load_rig, open_rig
from labrig.sim.config import WorldConfig
from labrig.sim.config_sample import GLASS_TRANSMISSION, WORLD_HEMOGLOBIN_RGB
from labrig.sim.render import regenerate, render_frame, snapshot
from labrig.sim.world import World


def cli(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stderr(out), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = int(exc.code or 0)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def session_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hemoglobin") / "s.h5"
    rc, out = cli(["run", "hemoglobin-reference", "--rig", "sim", "-o", str(path), "--no-progress"])
    assert rc == 0, out
    return path


# -- the simulated world --------------------------------------------------------------------------------------
def test_the_default_world_renders_as_before() -> None:
    w = World()
    assert set(snapshot(w)) == {"sample", "analyzer_mech_deg", "lens_cap", "illumination", "lasers"}
    assert "blood" not in WorldConfig().to_toml()


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), 6.0, True, "1"])
def test_the_blood_volume_is_validated(bad: object) -> None:
    with pytest.raises(ConfigError, match="blood_volume"):
        World().set_blood_volume(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("shift", [(3, 0), (0, 1000), (1.0, 2)])
def test_the_subject_shift_is_validated(shift: tuple) -> None:
    with pytest.raises(ConfigError, match="subject shift"):
        World().set_subject_shift(*shift)


def test_a_pressed_frame_is_paler_dimmer_shifted_and_regenerates() -> None:
    w = World()
    w.set_sample("skin")
    plain, _ = render_frame(w, 0.01)
    w.press_glass(True)
    pressed, meta = render_frame(w, 0.01)
    assert meta["state"]["blood_volume"] == pytest.approx(0.3) and meta["state"]["glass"]
    assert meta["render"]["glass"] == GLASS_TRANSMISSION and meta["state"]["shift_px"] == [4, -6]
    assert np.array_equal(regenerate(w.config, meta), pressed)
    w.press_glass(False)
    assert w.state.blood_volume == 1.0 and not w.state.glass and w.state.shift_px == (4, -6)
    assert float(np.mean(pressed)) != float(np.mean(plain))


# -- the step -------------------------------------------------------------------------------------------------
def test_the_shipped_protocol_plans_and_its_step_checks() -> None:
    spec = load_protocol("hemoglobin-reference")
    assert [s.step.type_name for s in spec.steps][-3:] == ["pair", "pressed_pair", "pressed_pair"]
    base = '[protocol]\nname = "t"\n\n[[step]]\ntype = "pressed_pair"\nsample = "skin"\n'
    with pytest.raises(ConfigError, match="hold_s = 500") as exc:
        parse_protocol(base + "hold_s = 500\n", "t.toml")
    assert exc.value.line == 7
    with pytest.raises(ConfigError, match="may name only"):
        parse_protocol(base + 'prompt = "press {where}"\n', "t.toml")
    with pytest.raises(ConfigError, match="roi"):
        parse_protocol(base + "roi = [1, 2]\n", "t.toml")


def test_the_operator_is_asked_to_lift_the_slide_when_the_capture_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    asked: list[tuple] = []
    op = SimpleNamespace(pressure=lambda sample, on, prompt="": asked.append((sample, on, prompt)))
    ctx = SimpleNamespace(operator=op, ensure_sample=lambda s: None, ensure_illumination=lambda on: None)

    def fail(self: Pair, ctx: object) -> None:
        raise InputError("camera gone", name="camera")

    monkeypatch.setattr(Pair, "run", fail)
    with pytest.raises(InputError, match="camera gone"):
        PressedPair(sample="S001-forearm", hold_s=7).run(ctx)  # type: ignore[arg-type]
    assert [(s, on) for s, on, _ in asked] == [("S001-forearm", True), ("S001-forearm", False)]
    assert "7 s" in asked[0][2] and "cuff" in asked[0][2] and "lift" in asked[1][2]


def test_the_dry_run_lists_the_pressed_steps() -> None:
    rc, out = cli(["run", "hemoglobin-reference", "--rig", "sim", "--dry-run"])
    assert rc == 0, out
    assert "blanched" in out and "pressed_pair" in out and "glass" in out


# -- the run and the command ----------------------------------------------------------------------------------
def test_the_run_finds_the_true_hemoglobin_vector(session_path: Path, tmp_path: Path) -> None:
    out_json = tmp_path / "basis.json"
    rc, out = cli(["hemoglobin-reference", str(session_path), "-o", str(out_json)])
    assert rc == 0, out
    assert "angle to the simulated skin's true b_H" in out and "Traceback" not in out
    data = json.loads(out_json.read_text(encoding="utf-8"))
    rec = data["hemoglobin_reference"]
    assert rec["angle_to_truth_deg"] < 2.0, rec  # the target
    b = np.array(data["hemoglobin"])
    truth = np.array(WORLD_HEMOGLOBIN_RGB)
    assert math.degrees(math.acos(b @ truth / np.linalg.norm(truth))) < 2.0
    assert rec["sigma_deg"] < 2.0 and rec["snr"] > 5 and rec["warnings"] == []
    assert rec["glass_density"] == pytest.approx([-math.log(GLASS_TRANSMISSION)] * 3, abs=2e-3)
    assert rec["captures"] == {"before": "0005_pair", "blanched": "0007_pair", "glass": "0009_pair"}
    # the file is what `labrig translucency --basis FILE` reads
    from labrig.ui.commands.translucency import _read_basis

    bm, bh = _read_basis(str(out_json))
    assert np.allclose(bh, b) and np.linalg.norm(bm) == pytest.approx(1.0)
    # an existing output is kept without --overwrite
    rc, out = cli(["hemoglobin-reference", str(session_path), "-o", str(out_json)])
    assert rc == 1 and "--overwrite" in out


def test_a_region_and_a_given_glass_density(session_path: Path) -> None:
    rc, out = cli(["hemoglobin-reference", str(session_path), "--region", "20,220,30,290", "--glass",
                   f"{-math.log(GLASS_TRANSMISSION):.5f}", "--melanin", "default"])
    assert rc == 0, out
    assert "region 20,220,30,290" in out
    angle = float(out.split("true b_H: ")[1].split(" deg")[0])
    assert angle < 2.0, out
    rc, out = cli(["hemoglobin-reference", str(session_path), "--glass", "none", "--melanin", "default"])
    assert rc == 0 and "warning: no glass reference" in out, out


@pytest.mark.parametrize(("argv", "words"), [
    (["--region", "0,999,0,10"], "outside"),
    (["--region", "a,b"], "four integers"),
    (["--region", "face.region.png"], "four integers"),  # a painted mask is refused here: the reference is a box
    (["--glass", "nan"], "--glass"),
    (["--blanched", "0099_pair"], "no PP/PS pair of that name"),
    (["--blanched", "0005_pair"], "too small against the noise"),  # the same capture twice: no difference
    (["--before", "0007_pair", "--blanched", "0005_pair"], "swapped"),
])
def test_bad_input_is_a_named_error(session_path: Path, argv: list[str], words: str) -> None:
    rc, out = cli(["hemoglobin-reference", str(session_path), "--melanin", "default", *argv])
    assert rc == 1 and words in out and "Traceback" not in out, out


def test_a_session_without_a_blanched_capture_is_named(tmp_path: Path) -> None:
    text = ('[protocol]\nname = "no-press"\n\n[[step]]\ntype = "white"\n\n[[step]]\ntype = "change_sample"\n'
            'sample = "skin"\n\n[[step]]\ntype = "pair"\nsample = "skin"\n')
    proto = tmp_path / "p.toml"
    proto.write_text(text, encoding="utf-8")
    path = tmp_path / "s.h5"
    rc, out = cli(["run", str(proto), "--rig", "sim", "-o", str(path), "--no-progress"])
    assert rc == 0, out
    rc, out = cli(["hemoglobin-reference", str(path)])
    assert rc == 1 and "no blanched capture" in out and "labrig run hemoglobin-reference" in out, out


class _NoBlanching(WorldOperator):
    """A slide laid on the skin without pressure: the glass and the move, no change of blood."""

    def pressure(self, sample: str, on: bool, prompt: str = "") -> None:
        self.world.set_glass(on)
        if on:
            self.world.set_subject_shift(4, -6)


def test_a_press_that_does_not_blanch_is_a_clear_error() -> None:
    from labrig.analysis.hemoglobin_reference import hemoglobin_reference, region_density
    from labrig.pipeline import pair_images
    from labrig.ui.commands.hemoglobin_ref import find_captures

    spec = load_protocol("hemoglobin-reference")
    rig = open_rig(load_rig("sim"), session_kind=spec.session_kind)
    try:
        session = start_session(spec, rig, None, operator_name="t", memory=True)
        op = _NoBlanching(rig.world, aliases={"S001-forearm": "skin"})
        assert Runner(spec, rig, session, op, handle_sigint=False).run() == "complete"
    finally:
        rig.close()
    caps = find_captures(session)
    dens = {k: region_density(pair_images(session, c).diffuse, name=c.name) for k, c in caps.items()}
    with pytest.raises(InputError, match="did not blanch"):
        hemoglobin_reference(dens["before"], dens["blanched"], glass=dens["glass"])


def test_a_resume_inside_the_pressed_step_presses_again_and_matches(session_path: Path, tmp_path: Path) -> None:
    """Interrupted after the blanched step's dark, the resume asks for the pressure again before its pair: the
    session matches the uninterrupted one capture for capture."""
    from _labrig_testing.sessions import session_digest

    from labrig.protocols import resume_protocol
    from labrig.session import open_session

    spec = load_protocol("hemoglobin-reference")
    path = tmp_path / "part.h5"
    rig = open_rig(load_rig("sim"), session_kind=spec.session_kind)
    try:
        session = start_session(spec, rig, path, operator_name="t")
        op = WorldOperator(rig.world, aliases={"S001-forearm": "skin"})
        runner = Runner(spec, rig, session, op, handle_sigint=False)
        orig, count = runner.ctx.archive, {"n": 0}

        def archive(*a, **k):
            name = orig(*a, **k)
            count["n"] += 1
            if count["n"] == 6:  # the blanched step's dark
                runner.request_pause()
                runner._safe_point()
            return name

        runner.ctx.archive = archive  # type: ignore[method-assign]
        assert runner.run() == "aborted"
        assert op.log[-1] == ("pressure", ("S001-forearm", False))  # lifted on the way out
        session.close()
    finally:
        rig.close()
    resumed = resume_protocol(path, progress=False, handle_sigint=False)
    assert resumed.status == "complete"
    with open_session(session_path, "r") as whole:
        assert session_digest(resumed) == session_digest(whole)
    resumed.close()


def test_translucency_leaves_the_pressed_pairs_out_of_the_sample_image(session_path: Path, tmp_path: Path) -> None:
    # before (a pair of skin), blanched (pressed, skin) and glass (pressed, white): the skin's image is the before
    # pair alone; averaged with the blanched one it would be an image of neither state
    skin1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"
    sample = "S001-forearm"  # the shipped protocol's subject sample
    for extra in ([], ["--sample", sample]):
        rc, out = cli(["translucency", str(session_path), "-o", str(tmp_path / f"o{len(extra)}.tif"), "--source-psf",
                       skin1, "--scale", "1.5", "--basis", "default", *extra])
        assert rc == 0, out
        assert f"1 PP/PS pair(s) of sample {sample}" in out, out
        left_out = "2 pressed pair(s) left out" if not extra else "1 pressed pair(s) left out"
        assert left_out in out, out
    assert (tmp_path / "o0.tif").read_bytes() == (tmp_path / "o2.tif").read_bytes()


def test_the_apps_save_records_the_unpressed_pairs(session_path: Path) -> None:
    from labrig.session import open_session
    from labrig.ui.app.saving import _pairs

    with open_session(session_path, "r") as s:
        sample, sources = _pairs(s, None)  # one sample once the pressed pairs are left out: no --sample needed
        pressed = {c.name for c in s.captures(kind="pair")} - set(sources)
    assert sample == "S001-forearm" and len(pressed) == 2, (sample, sources)
