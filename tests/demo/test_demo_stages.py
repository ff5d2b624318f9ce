"""The demo's stages (labrig.ui.demo), each on small inputs with a known answer; the whole demo is `make demo`."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from labrig.analysis.channel_psf import PSFSpec
from labrig.errors import ArchiveError
from labrig.session import MemorySession
from labrig.sim.config import AnalyzerConfig, WorldConfig
from labrig.ui import demo
from labrig.ui.report import Report


def _session(**kw) -> MemorySession:
    return MemorySession(protocol="demo", protocol_text="", operator="test", rig_toml="", steps=["s"], **kw)


def _table_rows(rep: Report) -> list[str]:
    return [p for p in rep.parts if p.startswith("<table>")]


def test_start_report_refuses_a_folder_holding_a_session(tmp_path):
    session_path, rep = demo.start_report(tmp_path / "out")
    assert session_path == tmp_path / "out" / "session.h5"
    assert rep.folder == tmp_path / "out" / "report" and rep.folder.is_dir()
    assert len(rep.parts) == 1 and "simulated rig" in rep.parts[0]
    session_path.write_bytes(b"")
    with pytest.raises(ArchiveError, match="choose an empty output folder"):
        demo.start_report(tmp_path / "out")


def test_world_truth_is_the_world_the_session_was_captured_in():
    wc = WorldConfig(seed=7)
    assert demo.world_truth(_session(sim_config=wc.to_toml())) == wc
    assert demo.world_truth(_session()) is None


def test_report_capture_shows_the_run_stats_and_the_true_analyzer_angle(tmp_path):
    s = _session()
    s.set_calibration("run_stats", {"frames_archived": 17, "frames_metering": 5, "darks_taken": 2,
                                    "darks_reused": 3, "bracket_frames": 4, "bracket_frames_max": 9,
                                    "laser_energy_mj": 1.5})
    s.set_calibration("polarizer", {"parallel_deg": 12.345, "parallel_sigma_deg": 0.05, "crossed_deg": 102.3,
                                    "crossed_sigma_deg": 0.07})
    truth = WorldConfig()
    rep = Report(tmp_path, "t")
    demo.report_capture(rep, s, "demo", 3.0, truth)
    stats, polarizer = _table_rows(rep)
    assert "<td>2 / 3</td>" in stats and "<td>4 / 9</td>" in stats and "<td>17</td>" in stats
    assert "12.35 ± 0.05" in polarizer and "102.30 ± 0.07" in polarizer
    assert f"{truth.analyzer.offset_deg % 180:.2f}" in polarizer  # 12.30: the angle a calibration must find


def test_polarizer_rows_name_the_truth_only_when_simulated():
    cal = {"parallel_deg": 192.0, "parallel_sigma_deg": 0.1, "crossed_deg": 102.0, "crossed_sigma_deg": 0.1}
    assert len(demo.polarizer_rows(cal, None)) == 2
    truth = WorldConfig().replace(analyzer=AnalyzerConfig(offset_deg=192.0))
    assert demo.polarizer_rows(cal, truth)[-1] == ["true parallel (simulated world)", "12.00"]  # modulo 180


def test_truth_rows_pair_each_fit_with_the_true_coefficients_of_its_channel():
    truth = WorldConfig()
    rows = [{"sample": "phantom_0.5", "channel": "G", "mua_median": 0.1, "musp_median": 2.0},
            {"sample": "no-such-sample", "channel": "R", "mua_median": 0.1, "musp_median": 2.0},
            {"sample": "skin", "channel": "B", "mua_median": 0.3, "musp_median": 1.0}]
    out = demo.truth_rows(rows, truth)
    assert [r[:2] for r in out] == [["phantom_0.5", "G"], ["skin", "B"]]
    p, skin = truth.sample("phantom_0.5"), truth.sample("skin")
    assert out[0][3] == p.mua[1] and out[0][5] == p.musp[1]
    assert out[1][3] == skin.mua[2] and out[1][5] == skin.musp[2]


def _spec(mua: float, musp: float) -> PSFSpec:
    return PSFSpec("dipole", ((mua, musp),) * 3, (("n", 1.4),))


def test_validate_needs_the_source_phantom_and_a_second_one():
    img = np.ones((32, 32, 3))
    specs = {s: _spec(0.01, 1.0) for s in demo.PHANTOMS}
    assert demo.validate({"phantom_0.5": img}, specs, 0.1) == []
    assert demo.validate({"phantom_0.2": img, "phantom_0.1": img}, specs, 0.1) == []
    assert demo.validate({"phantom_0.5": img, "phantom_0.2": img}, specs, None) == []


def test_validate_synthesizes_a_phantom_with_the_same_psf_as_its_own_image():
    """Same PSF, same image: deconvolving and convolving again with one kernel gives the image back."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:64, 0:64]
    img = 1.0 + 0.3 * ((x // 8 + y // 8) % 2)[..., None] * np.ones(3) + 0.001 * rng.standard_normal((64, 64, 3))
    specs = {"phantom_0.5": _spec(0.01, 1.0), "phantom_0.2": _spec(0.01, 1.0)}
    (c,) = demo.validate({"phantom_0.5": img, "phantom_0.2": img}, specs, 0.1)
    assert c.target == "phantom_0.2"
    assert c.error_method == pytest.approx(0.0, abs=1e-6)


def test_report_validation_draws_the_profiles_and_images_of_each_comparison(tmp_path):
    rng = np.random.default_rng(1)
    img = 1.0 + 0.1 * rng.random((48, 48, 3))
    images = {"phantom_0.5": img, "phantom_0.2": img}
    comparisons = demo.validate(images, {s: _spec(0.01, 1.0) for s in images}, 0.1)
    rep = Report(tmp_path, "t")
    demo.report_validation(rep, images, comparisons)
    (table,) = _table_rows(rep)
    assert table.count("<tr><td>phantom_0.2</td>") == 1
    assert (tmp_path / "profiles.png").is_file() and (tmp_path / "phantoms.png").is_file()
    empty = Report(tmp_path / "none", "t")
    demo.report_validation(empty, {}, [])
    assert not any(p.startswith("<figure>") for p in empty.parts) and "<tbody></tbody>" in empty.parts[-1]


def test_face_targets_scale_the_mean_free_path():
    """Lengths times k means inverse lengths over k (the diffusion equation depends on mu * r only)."""
    targets = demo.face_targets(_spec(0.02, 1.6))
    assert list(targets) == [2.0, 0.5]
    assert targets[2.0].theta == ((0.01, 0.8),) * 3
    assert targets[0.5].theta == ((0.04, 3.2),) * 3


class _Sep:
    def __init__(self, B: np.ndarray) -> None:
        self.B = B
        self.score = 0.5
        self.diagnostics = {"noise_fraction": 0.1, "physical": True}


class _Choice:
    def __init__(self, source: str) -> None:
        self.source, self.reason = source, "because"


def _rotated(v: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """Rodrigues' rotation of v about a unit axis."""
    k, t = axis / np.linalg.norm(axis), math.radians(deg)
    return v * math.cos(t) + np.cross(k, v) * math.sin(t) + k * (k @ v) * (1 - math.cos(t))


def test_separation_rows_measure_the_angle_to_the_true_pigment_vectors():
    skin = WorldConfig().sample("skin").skin
    bm, bh = np.asarray(skin.b_melanin), np.asarray(skin.b_hemoglobin)
    B = np.stack([-2.0 * bm, _rotated(bh, np.cross(bh, bm), 5.0)], axis=1)  # sign and length do not count
    rows = demo.separation_rows(_Sep(B), _Choice("ica"), WorldConfig())
    assert rows[5] == ["basis used for the translucency change", "ICA (because)"]
    angles = dict(r for r in rows if "angle" in str(r[0]))
    assert angles["ICA melanin: angle to the true vector (deg)"] == pytest.approx(0.0, abs=1e-5)
    assert angles["ICA hemoglobin: angle to the true vector (deg)"] == pytest.approx(5.0, abs=1e-6)
    plain = demo.separation_rows(_Sep(B), _Choice("default"), None)
    assert len(plain) == 6 and plain[5][1] == "published default vectors (because)"


def test_report_face_says_so_without_a_face(tmp_path):
    rep = Report(tmp_path, "t")
    demo.report_face(rep, _session(), {}, None, seed=0)
    assert rep.parts[-1] == "<p>No face capture with a fitted PSF in this session.</p>"


def test_report_monte_carlo_says_why_it_was_not_run(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "labrig.ui.phantoms_report", None)  # import raises ImportError
    rep = Report(tmp_path, "t")
    demo.report_monte_carlo(rep, seed=0)
    assert rep.parts[-1].startswith("<p>Monte Carlo numerical phantoms not run:")


def test_finish_report_writes_the_timings(tmp_path):
    rep = Report(tmp_path, "t")
    path = demo.finish_report(rep, {"capture": 1.25, "fits": 2.5})
    html = path.read_text(encoding="utf-8")
    assert path == tmp_path / "index.html"
    assert "<h2>Timings</h2>" in html and "<td>capture</td>" in html and "<td>fits</td>" in html


def test_the_alias_is_the_staged_demo():
    import labrig.demo

    assert labrig.demo.run_demo is demo.run_demo


def test_report_photo_runs_the_cli_path_on_a_shipped_portrait(tmp_path):
    from labrig.ui import photos

    if photos.photo_path("grace_hopper") is None:
        pytest.skip("matplotlib, which ships the photograph, is not installed")
    rep = Report(tmp_path / "r", "t")
    scores = demo.report_photo(rep)
    assert scores is not None
    assert scores["largest change outside the skin at x2 (8-bit levels)"] <= 3
    assert scores["face mean colour shift at x2 (largest channel, %)"] <= 3
    assert scores["drawn face skin inside the skin map (%)"] >= 90
    assert (tmp_path / "r" / "photo.png").exists()
    assert any("skin map:" in p for p in rep.parts)  # the CLI's own report lines
    # as the CLI reads the file: the JPEG's own noise model (the demo took the white level), and at the scale its face
    # implies, so the command's scale warning is not in the report
    assert any("JPEG noise per spatial frequency" in p for p in rep.parts)
    assert not any("cannot be right for a face" in p for p in rep.parts)


def test_face_uncertainty_is_none_without_a_posterior():
    """No skin fit with a chain in the session: the face figure goes without the uncertainty map."""
    spec = PSFSpec("dipole", ((0.03, 0.8),) * 3, (("n", 1.4),))
    assert demo.face_uncertainty(_session(), None, spec, 0.1, 2.0) is None
