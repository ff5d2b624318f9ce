"""End to end on the simulated bench: ``labrig run psf-spot`` then ``labrig fit-psf SESSION.h5``; the fitted
optics must match the simulated sample's (read from the session's own world configuration)."""

from __future__ import annotations

import json
import shutil
import tomllib

import pytest

from labrig.session import open_session
from labrig.ui.cli import main


@pytest.fixture(scope="module")
def psf_spot_session(tmp_path_factory):
    """One ``labrig run psf-spot --rig sim`` session (phantom_0.5, three lines); each test fits a copy."""
    path = tmp_path_factory.mktemp("psf_spot") / "psf.h5"
    assert main(["run", "psf-spot", "--rig", "sim", "-o", str(path), "--no-progress"]) == 0
    return path


def _world_sample(path):
    with open_session(path) as s:
        world = tomllib.loads(s.sim_config)
        sample_id = s.captures(kind="psf")[0].sample
    sample = next(x for x in world["samples"] if x["id"] == sample_id)
    waists = {line["waist_mm"] for line in world["lasers"]}
    assert len(waists) == 1
    return sample, waists.pop()


@pytest.mark.slow
def test_psf_spot_session_fits_match_simulated_sample(psf_spot_session, tmp_path, capsys):
    path = tmp_path / "psf.h5"
    shutil.copy(psf_spot_session, path)
    capsys.readouterr()
    sample, waist = _world_sample(path)
    assert sample["psf_model"] == "dipole"
    # the world renders exact transport (issue 15): fit-psf's default model is the exact-transport one, mc, at
    # the phantom kind's g and n (labrig.psf_archive.SAMPLE_OPTICS, the world's phantom's: the dipole is 3x off in
    # mua on this world); its fit is adequate, exit 0. (With the raw fit table the green fit's residuals had
    # structure, runs z -3.3, from the table's noise as it moved with musp; the fit table is smoothed in ln r*
    # since, docs/physics.md section 15, and that warning is gone.)
    assert main(["fit-psf", str(path), "--beam-waist-mm", str(waist)]) == 0
    captured = capsys.readouterr()
    out = json.JSONDecoder().raw_decode(captured.out)[0]
    (optics,) = out["optics"].values()
    assert (optics["g"], optics["n"]) == (sample["g"], sample["n"]) and optics["kind"] == "phantom"
    assert f"(phantom) g {sample['g']:g}, n {sample['n']:g}" in captured.err
    assert [w for f in out["fitted"] for w in f.get("warnings", [])] == []
    assert "note:" not in captured.err  # the world's own model: no hint
    assert {f["channel"] for f in out["fitted"]} == {"R", "G", "B"}
    for f in out["fitted"]:
        c = "RGB".index(f["channel"])
        assert f["converged"]
        # no flat field in this protocol: the simulated 5 % corner vignetting steepens the tail, biasing mua
        # high by a few percent (with the vignetting divided out the error is < 0.5 %, see the report)
        assert f["params"]["mua"]["median"] == pytest.approx(sample["mua"][c], rel=0.06)
        assert f["params"]["musp"]["median"] == pytest.approx(sample["musp"][c], rel=0.03)
        for q in ("mua", "musp"):  # the world's truth inside each 95 % interval (issue 15: seeds 1-4 all hold it)
            lo, hi = f["params"][q]["ci95"]
            assert lo <= sample[q][c] <= hi, (f["channel"], q, lo, hi, sample[q][c])


@pytest.mark.slow
def test_psf_spot_dipole_is_not_adequate_on_exact_transport(psf_spot_session, tmp_path, capsys):
    """The adequacy checks keep their power on the rig's own spot (docs/physics.md section 15, "Adequacy on the
    simulated rig's own spot"): ``labrig fit-psf SESSION --model dipole`` (the default before) fails them on all
    three lines (chi^2/dof 2.8e3-3.2e4, jitter 64-227x the noise on world seeds 1-4), as the world renders exact
    transport; so does mc at skin's g 0.8, n 1.4 on the green line (runs z -4.4); the CLI names the world's model."""
    sample, waist = _world_sample(psf_spot_session)
    path = tmp_path / "psf.h5"
    shutil.copy(psf_spot_session, path)
    capsys.readouterr()
    assert main(["fit-psf", str(path), "--model", "dipole"]) == 3  # diffusion, on exact transport
    captured = capsys.readouterr()
    out = json.JSONDecoder().raw_decode(captured.out)[0]
    assert {f["channel"] for f in out["fitted"]} == {"R", "G", "B"}
    for f in out["fitted"]:
        c = "RGB".index(f["channel"])
        assert f["analysis"].endswith("/dipole")
        assert not f["checks_ok"]
        assert any(w.startswith("not adequate: chi^2/dof") for w in f["warnings"]), f["warnings"]
        lo, hi = f["params"]["mua"]["ci95"]
        assert lo > sample["mua"][c]  # the dipole's mua: 2.4-3x the truth, its interval far above it
    want = f"--model mc --g {sample['g']:g} --n {sample['n']:g} --beam-waist-mm {waist:g}"
    assert "note: this session is simulated" in captured.err and want in captured.err

    path2 = tmp_path / "psf_g08.h5"
    shutil.copy(psf_spot_session, path2)
    assert main(["fit-psf", str(path2), "--model", "mc", "--g", "0.8", "--n", "1.4"]) == 3
    captured = capsys.readouterr()
    out = json.JSONDecoder().raw_decode(captured.out)[0]
    green = next(f for f in out["fitted"] if f["channel"] == "G")
    assert any(w.startswith("not adequate: the normalized residuals have structure") for w in green["warnings"])
    assert want in captured.err
