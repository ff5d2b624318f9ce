"""``labrig sim mc``'s estimator and stop flags: --target-on, --roulette, --exit-scoring, --mcml-estimator."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from labrig.errors import ConfigError
from labrig.sim import mc_cli
from labrig.sim.montecarlo import MCML_ROULETTE, Layer, simulate

SLAB = ["--mua", "1", "--mus", "9", "--g", "0.75", "--n", "1", "--thickness", "0.2"]
LAYER = Layer(mua=1.0, mus=9.0, g=0.75, n=1.0, thickness=0.2)


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="labrig sim mc")
    mc_cli.add_arguments(parser)
    return parser.parse_args(argv)


def _run(argv: list[str], capsys) -> dict:
    assert mc_cli.run(_parse([*argv, "--json"])) == 0
    return json.loads(capsys.readouterr().out)


def test_mcml_estimator_is_the_api_s_mcml_estimator_and_agrees_with_mcml(capsys):
    out = _run([*SLAB, "--photons", "20000", "--seed", "5", "--threads", "1", "--mcml-estimator"], capsys)
    api = simulate(LAYER, photons=20_000, seed=5, threads=1, roulette=MCML_ROULETTE, exit_scoring="all-or-none")
    assert (out["Rd"], out["Rd_se"], out["Tt"]) == (api.Rd, api.Rd_se, api.Tt)
    same = _run([*SLAB, "--photons", "20000", "--seed", "5", "--threads", "1", "--roulette", "mcml",
                 "--exit-scoring", "all-or-none"], capsys)
    assert (same["Rd"], same["Tt"]) == (out["Rd"], out["Tt"])
    # MCML manual (Wang & Jacques 1995) Table 6.1, this slab: Rd 0.09739, Tt 0.66096
    assert abs(out["Rd"] - 0.09739) < 4 * out["Rd_se"] and abs(out["Tt"] - 0.66096) < 4 * out["Tt_se"]
    # a medium where the estimators part (n 1.4: internal reflection; deep, weakly absorbing: roulette): the
    # default is another sample of the same expectation, with fewer interactions per photon
    deep = ["--mua", "0.01", "--mus", "1", "--g", "0.9", "--n", "1.4", "--photons", "20000", "--seed", "5",
            "--threads", "1"]
    mcml, ours = _run([*deep, "--mcml-estimator"], capsys), _run(deep, capsys)
    assert mcml["Rd"] != ours["Rd"] and abs(mcml["Rd"] - ours["Rd"]) < 4 * math.hypot(mcml["Rd_se"], ours["Rd_se"])


def test_roulette_pair_reaches_the_simulation(capsys):
    out = _run([*SLAB, "--photons", "10000", "--seed", "2", "--threads", "1", "--roulette", "0.5,0.5"], capsys)
    api = simulate(LAYER, photons=10_000, seed=2, threads=1, roulette=(0.5, 0.5))
    other = simulate(LAYER, photons=10_000, seed=2, threads=1, roulette=(0.001, 0.5))
    assert out["Rd"] == api.Rd and api.Rd != other.Rd


def test_target_on_r_r_stops_on_the_median_error_of_the_bins(capsys):
    argv = [*SLAB, "--target-error", "0.05", "--radial-bins", "8", "--r-max", "0.8", "--seed", "1"]
    on_rr = _run([*argv, "--target-on", "R_r"], capsys)
    rel = np.array(on_rr["R_r_se"], dtype=float) / np.array(on_rr["R_r"])
    assert on_rr["converged"] and np.median(rel) <= 0.05  # the stop's own definition, recomputed from the output
    on_rd = _run(argv, capsys)  # the default target: Rd, which reaches 5 % with far fewer photons
    assert on_rd["converged"] and on_rd["Rd_se"] / on_rd["Rd"] <= 0.05 and on_rd["photons"] < on_rr["photons"]
    explicit = _run([*argv, "--target-on", "Rd"], capsys)
    assert {k: v for k, v in explicit.items() if k != "seconds"} == {k: v for k, v in on_rd.items() if k != "seconds"}


@pytest.mark.parametrize("value, said", [("0,0.1", "must be in (0, 1]"), ("1e-4", "THRESHOLD,CHANCE"),
                                         ("0.1,x", "'x' is not a number"), ("2,0.1", "must be in (0, 1]"),
                                         ("nan,0.1", "must be in (0, 1]")])
def test_bad_roulette_is_a_usage_error_naming_it(value, said, capsys):
    with pytest.raises(SystemExit) as stop:
        _parse([*SLAB, "--photons", "10", "--roulette", value])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--roulette" in err and said in err


@pytest.mark.parametrize("flag, value", [("--exit-scoring", "some"), ("--target-on", "Tt")])
def test_bad_choices_are_usage_errors_naming_the_option(flag, value, capsys):
    with pytest.raises(SystemExit) as stop:
        _parse([*SLAB, "--target-error", "0.1", flag, value])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and flag in err and "invalid choice" in err


@pytest.mark.parametrize("argv, source, said", [
    (["--photons", "100", "--target-on", "Rd"], "--target-on", "give --target-error too"),
    (["--target-error", "0.1", "--target-on", "R_r"], "--target-on", "add --radial-bins"),
    (["--photons", "100", "--mcml-estimator", "--roulette", "0.1,0.1"], "--mcml-estimator", "either it"),
    (["--photons", "100", "--mcml-estimator", "--exit-scoring", "expected"], "--mcml-estimator", "either it"),
])
def test_inconsistent_flags_are_config_errors_naming_the_option(argv, source, said):
    with pytest.raises(ConfigError) as err:
        mc_cli.run(_parse([*SLAB, *argv]))
    assert err.value.source == source and said in str(err.value)


def test_help_names_the_flags(capsys):
    with pytest.raises(SystemExit):
        _parse(["--help"])
    text = capsys.readouterr().out
    for flag in ("--target-on", "--roulette", "--exit-scoring", "--mcml-estimator", "THRESHOLD,CHANCE"):
        assert flag in text


def test_through_the_labrig_command_line_a_bad_value_is_no_traceback():
    cmd = [sys.executable, "-m", "labrig", "sim", "mc", *SLAB, "--photons", "2000", "--json"]
    ok = subprocess.run([*cmd, "--mcml-estimator"], capture_output=True, text=True, timeout=120, check=False)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["photons"] == 2000
    bad = subprocess.run([*cmd, "--target-on", "R_r"], capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 1 and "--target-on" in bad.stderr and "Traceback" not in bad.stderr
