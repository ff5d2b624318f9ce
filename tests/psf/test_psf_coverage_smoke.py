"""Smoke run of bench/psf_coverage.py: two seeds of the simulated rig (a small world, one laser line, the 0.5 %
phantom and the white standard), captured, merged, profiled and fitted with the exact-transport 'mc' model through
labrig.psf_archive.fit_session, and with the amplitude fixed by the white standard (labrig.psf_absolute)."""

from __future__ import annotations

import json
import math

import pytest
from _labrig_testing.benches import load_bench

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def bench():
    mod = load_bench("psf_coverage")
    return mod


@pytest.fixture(scope="module")
def result(bench, tmp_path_factory):
    out = tmp_path_factory.mktemp("coverage") / "cov.json"
    assert bench.main(["--seeds", "2", "--samples", "phantom_0.5", "--models", "mc", "--json", str(out)]) == 0
    return json.loads(out.read_text(encoding="utf-8"))


def test_binomial_se_is_the_binomial_formula(bench):
    assert bench.binomial_se(0.95, 200) == pytest.approx(math.sqrt(0.95 * 0.05 / 200))
    assert bench.binomial_se(0.68, 0) != bench.binomial_se(0.68, 0)  # NaN without intervals


def test_coverage_table_counts_hits(bench):
    rows = [{"model": "m", "kind": "k", "param": "mua", "median": m, "ci95": [0.5, 1.5], "ci68": [0.9, 1.1],
             "truth": t, "checks_ok": True, "sample": "s", "channel": "G"}
            for t, m in ((1.0, 1.0), (1.2, 1.0), (2.0, 1.0), (1.05, 1.0))]
    (e,) = bench.coverage_table(rows)
    assert (e["n"], e["cover95"], e["cover68"]) == (4, 0.75, 0.5)
    assert e["pairs"] == 1  # one (sample, line): one draw of the fit table's error
    assert e["bias_pct"] == pytest.approx(100 * (0 - 0.2 / 1.2 - 0.5 - 0.05 / 1.05) / 4)
    assert e["seed_sd_ratio"] == 0.0  # the same median every seed
    rows[0]["median"] = 1.2  # medians 1.2, 1, 1, 1: sd 0.1 against a posterior sd of 0.1
    assert bench.coverage_table(rows)[0]["seed_sd_ratio"] == pytest.approx(1.0)


def test_the_table_has_one_row_per_model_kind_and_parameter(result):
    table = result["coverage"]
    assert {(e["model"], e["kind"], e["param"]) for e in table} == {
        (m, "phantom", q) for m in ("mc", "mc-abs") for q in ("mua", "musp", "mueff")}
    for e in table:
        assert e["n"] == 2  # two seeds, one line, one phantom
        assert 0 <= e["cover95"] <= 1 and 0 <= e["cover68"] <= 1
        assert e["se95"] == pytest.approx(math.sqrt(0.95 * 0.05 / 2))
    assert {r["seed"] for r in result["rows"]} == {1000, 1001}
    # each seed is another draw of the world's noise: the fits differ
    med = {(r["model"], r["param"]): [] for r in result["rows"]}
    for r in result["rows"]:
        med[(r["model"], r["param"])].append(r["median"])
    assert all(len(set(v)) == 2 for v in med.values()), med


def test_the_mc_intervals_hold_the_worlds_truth(result):
    """The world renders exact transport from tables made with other seeds than the fit's: the mc model's 95 %
    intervals hold the truth (the bench's long run measures how often)."""
    for r in result["rows"]:
        if r["model"] == "mc" and r["param"] in ("mua", "musp"):
            lo, hi = r["ci95"]
            assert lo <= r["truth"] <= hi, r
            assert r["ci68"][0] >= lo and r["ci68"][1] <= hi


def test_the_white_standard_narrows_the_intervals(result):
    """The amplitude fixed by the laser spot on the white standard leaves mua's 95 % interval narrower than the
    free amplitude's, and the fit close to the truth (within 5 %)."""
    by = {(r["model"], r["seed"], r["param"]): r for r in result["rows"]}
    for seed in (1000, 1001):
        for q in ("mua", "musp"):
            free, fixed = by[("mc", seed, q)], by[("mc-abs", seed, q)]
            w_free = free["ci95"][1] - free["ci95"][0]
            w_fixed = fixed["ci95"][1] - fixed["ci95"][0]
            assert w_fixed < 0.8 * w_free, (q, w_fixed, w_free)
            assert fixed["median"] == pytest.approx(fixed["truth"], rel=0.05)
