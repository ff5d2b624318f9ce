"""End to end on the simulated bench: ``labrig run psf-spot`` then ``labrig fit-psf SESSION.h5``; the fitted
optics must match the simulated sample's (read from the session's own world configuration)."""

from __future__ import annotations

import json
import tomllib

import pytest

from labrig.session import open_session
from labrig.ui.cli import main


@pytest.mark.slow
def test_psf_spot_session_fits_match_simulated_sample(tmp_path, capsys):
    path = tmp_path / "psf.h5"
    assert main(["run", "psf-spot", "--rig", "sim", "-o", str(path), "--no-progress"]) == 0
    capsys.readouterr()
    with open_session(path) as s:
        world = tomllib.loads(s.sim_config)
        sample_id = s.captures(kind="psf")[0].sample
    sample = next(x for x in world["samples"] if x["id"] == sample_id)
    assert sample["psf_model"] == "dipole"
    waists = {line["waist_mm"] for line in world["lasers"]}
    assert len(waists) == 1
    # the world renders exact transport (issue 15): fit the exact-transport model of the sample's g and n (the
    # dipole is 3x off in mua on this world); its fit is adequate, exit 0. (With the raw fit table the green
    # fit's residuals had structure, runs z -3.3, from the table's noise as it moved with musp; the fit table is
    # smoothed in ln r* since, docs/physics.md section 15, and that warning is gone.)
    assert main(["fit-psf", str(path), "--model", "mc", "--g", str(sample["g"]), "--n", str(sample["n"]),
                 "--beam-waist-mm", str(waists.pop())]) == 0
    out = json.JSONDecoder().raw_decode(capsys.readouterr().out)[0]
    assert [w for f in out["fitted"] for w in f.get("warnings", [])] == []
    assert {f["channel"] for f in out["fitted"]} == {"R", "G", "B"}
    for f in out["fitted"]:
        c = "RGB".index(f["channel"])
        assert f["converged"]
        # no flat field in this protocol: the simulated 5 % corner vignetting steepens the tail, biasing mua
        # high by a few percent (with the vignetting divided out the error is < 0.5 %, see the report)
        assert f["params"]["mua"]["median"] == pytest.approx(sample["mua"][c], rel=0.06)
        assert f["params"]["musp"]["median"] == pytest.approx(sample["musp"][c], rel=0.03)
