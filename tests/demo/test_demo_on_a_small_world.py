"""The demo's capture and fit stages on a small simulated world (a quarter of the pixels, one laser line), checked
against what the world holds: its analyzer angle, its samples' coefficients, its captures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _labrig_testing.sessions import SMALL_SENSOR, write_small_world

from labrig.analysis.channel_psf import PSFSpec
from labrig.session import open_session
from labrig.ui import demo

pytestmark = pytest.mark.slow

SIM_RIG = Path(__file__).resolve().parents[2] / "labrig" / "rigs" / "sim.toml"
PROTOCOL = """[protocol]
name = "demo-small"
description = "The demo's steps on two samples with one laser line."

[[step]]
type = "polarizer_calibration"
sample = "phantom_0.5"
step_deg = 15

[[step]]
type = "white"
sample = "white"

[[series]]
samples = ["phantom_0.5"]
steps = [
  { type = "change_sample" },
  { type = "pair" },
  { type = "psf", lines = ["red"], power_mw = 2.0, max_frames = 4 },
]
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(session path, protocol name) after the capture and fit stages on the small world."""
    folder = tmp_path_factory.mktemp("demo-small")
    world = write_small_world(folder)
    text = SIM_RIG.read_text(encoding="utf-8")
    assert "instant = true" in text and "pixel_mm = 0.05" in text
    text = text.replace("instant = true", f"instant = true\nworld_config = {json.dumps(str(world))}", 1)
    rig = folder / "rig.toml"
    rig.write_text(text.replace("pixel_mm = 0.05", "pixel_mm = 0.1"), encoding="utf-8")
    (folder / "demo-small.toml").write_text(PROTOCOL, encoding="utf-8")
    session_path, _rep = demo.start_report(folder / "out")
    name, _seconds = demo.capture(str(rig), session_path, protocol=str(folder / "demo-small.toml"), progress=False)
    demo.fit(session_path, seed=0)
    return session_path, name


def test_capture_archives_the_protocol_and_finds_the_true_analyzer_angle(run):
    session_path, name = run
    with open_session(session_path) as s:
        assert name == s.protocol == "demo-small"
        assert [c.kind for c in s.captures(kind="pair")] == ["pair"]
        assert [c.sample for c in s.captures(kind="psf")] == ["phantom_0.5"]
        truth = demo.world_truth(s)
        cal = s.calibration("polarizer")
    assert truth is not None and truth.sensor.width == SMALL_SENSOR[0]
    assert cal is not None
    err = (cal["parallel_deg"] - truth.analyzer.offset_deg + 90) % 180 - 90
    assert abs(err) <= max(4 * cal["parallel_sigma_deg"], 0.5)


def test_fit_records_the_demo_settings_and_pairs_each_fit_with_the_world_truth(run, tmp_path):
    """The fit stage fits each lit channel with exact transport (the 'mc' model at the phantoms' g 0.6, n 1.41),
    flat-fielded by the last white reference; the report pairs each fit with the world's own coefficients of that
    sample and channel, and the world's truth lies inside the fit's 95 % intervals (the world renders exact
    transport from tables made with other seeds than the fit's)."""
    from labrig.psf_archive import fit_path
    from labrig.ui.report import Report

    session_path, _ = run
    rep = Report(tmp_path, "t")
    with open_session(session_path) as s:
        truth = demo.world_truth(s)
        whites = [c.name for c in s.captures(kind="white")]
        rows, specs = demo.report_fits(rep, s, truth, seed=0)
        found = s.analysis(fit_path(rows[0]["capture"], "R", "mc"))
    assert [(r["sample"], r["channel"]) for r in rows] == [("phantom_0.5", "R")]  # the red line lights R
    assert specs == {}  # one line: no sample has all three channels fitted
    assert rows[0]["settings"]["n"] == 1.41 and rows[0]["settings"]["g"] == 0.6
    assert found is not None and found[1]["flat_capture"] == whites[-1] and whites[-1] in found[1]["sources"]
    ((sample, channel, mua, mua_true, musp, musp_true),) = demo.truth_rows(rows, truth)
    p = truth.sample("phantom_0.5")
    assert (mua, musp) == (rows[0]["mua_median"], rows[0]["musp_median"])
    assert (mua_true, musp_true) == (p.mua[0], p.musp[0])
    lo, hi = rows[0]["mua_ci95"]
    assert lo <= mua_true <= hi, (lo, mua_true, hi)
    lo, hi = rows[0]["musp_ci95"]
    assert lo <= musp_true <= hi, (lo, musp_true, hi)
    assert (tmp_path / "psf_profile.png").is_file() and (tmp_path / "psf_corner.png").is_file()


def test_phantom_images_are_the_diffuse_images_of_the_fitted_phantoms(run):
    session_path, _ = run
    spec = PSFSpec("dipole", ((0.01, 1.0),) * 3, (("n", 1.4),))
    with open_session(session_path) as s:
        images, pixel_mm = demo.phantom_images(s, {"phantom_0.5": spec, "skin": spec})
        assert demo.phantom_images(s, {}) == ({}, None)
    assert list(images) == ["phantom_0.5"]
    h, w = SMALL_SENSOR[1] // 2, SMALL_SENSOR[0] // 2  # one RGB value per Bayer tile
    assert images["phantom_0.5"].shape == (h, w, 3) and pixel_mm == pytest.approx(0.2)
    assert np.all(np.isfinite(images["phantom_0.5"])) and images["phantom_0.5"].mean() > 0
