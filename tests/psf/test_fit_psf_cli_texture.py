"""``labrig fit-psf SESSION.h5 --texture auto|on|off`` (docs/physics.md section 15): the likelihood each fit used is
recorded (attr ``covariance``); a phantom under the default "auto" fits with independent bins, "on" with the full
covariance; an unknown mode is a usage error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _labrig_testing.batch_sessions import FIT, make_psf_session

from labrig.psf_archive import fit_path
from labrig.session import open_session
from labrig.ui.cli import main


def _covariances(path: Path) -> dict[str, str]:
    with open_session(path) as s:
        cap = s.captures(kind="psf")[0].name
        return {ch: s.analysis(fit_path(cap, ch, "dipole"))[1]["covariance"] for ch in ("G", "R")}


def test_texture_modes_choose_the_likelihood(tmp_path, capsys):
    path = make_psf_session(tmp_path / "s.h5", 4)
    base = ["fit-psf", str(path), "--model", "dipole", "--n", "1.4", "--seed", "3", "--nwalkers", "16",
            "--max-steps", str(FIT["max_steps"]), "--accept-warnings"]
    assert main(base) == 0
    assert _covariances(path) == {"G": "diagonal", "R": "diagonal"}  # a phantom: independent bins
    assert main([*base, "--texture", "on"]) == 0  # another fingerprint: refitted
    assert _covariances(path) == {"G": "full", "R": "full"}
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        main([*base, "--texture", "sometimes"])
    assert err.value.code == 2
    assert "--texture" in capsys.readouterr().err


def test_texture_is_refused_for_a_profile_csv(tmp_path, capsys):
    from labrig.analysis.psf_profile import RadialProfile

    csv = tmp_path / "p.csv"
    r = [0.2, 0.4, 0.8, 1.6, 3.2]
    csv.write_text(RadialProfile(r_mm=np.array(r), value=np.array([5.0, 3, 1.5, 0.5, 0.1]),
                                 sigma=np.full(5, 0.01), n_pixels=np.full(5, 10)).to_csv(), encoding="utf-8")
    assert main(["fit-psf", "--profile", str(csv), "--texture", "on"]) == 1
    err = capsys.readouterr().err
    assert "--texture" in err and "SESSION.h5" in err
