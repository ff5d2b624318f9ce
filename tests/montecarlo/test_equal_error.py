"""labrig's estimator (roulette by transport length, expected exit scoring) and the adaptive stop rule.

Both estimator choices are unbiased by construction; here they are checked against adding-doubling and the MCML
manual's tables, against MCML's own estimator run by the same kernel (within the combined standard errors), and
for what they are for: fewer interactions per photon at about the same variance per photon (a count, not a
time; the times are in bench/mc_equal_error.py). A few seconds in all on two cores.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from labrig.errors import ConfigError
from labrig.sim import montecarlo as mc
from labrig.sim.montecarlo import MCML_ROULETTE, Layer, roulette_thresholds, simulate

MCML = {"roulette": MCML_ROULETTE, "exit_scoring": "all-or-none"}


def test_roulette_threshold_is_the_weight_left_after_fifteen_transport_mfp():
    # a^(15 n_tr), a = mus/mut, n_tr = mut/(mua + mus'), clipped to [1e-4, 0.2]
    g_case = Layer(0.5, 10.0, 0.9, 1.4)  # a = 10/10.5, n_tr = 10.5/1.5 = 7
    expect = (10.0 / 10.5) ** (15.0 * 7.0)
    assert roulette_thresholds([g_case])[0] == pytest.approx(expect, rel=1e-12)
    assert 1e-3 < expect < 1e-2
    weak = Layer(0.01, 1.0, 0.9, 1.4)  # the case: a^(15 n_tr) = 0.25 -> 0.2
    strong = Layer(1.0, 2.0, 0.5, 1.0)  # a^(15 n_tr) = 1.1e-4 -> MCML's 1e-4 region
    clear = Layer(1e-9, 0.0, 0.0, 1.0, 1.0)  # nothing scatters: a = 0
    th = roulette_thresholds([weak, strong, clear, Layer(0.0, 9.0, 0.75, 1.0, 1.0)])
    assert th[0] == 0.2 and th[3] == 0.2  # no absorption: the upper clip
    assert th[1] == pytest.approx((2.0 / 3.0) ** 22.5, rel=1e-12) and th[2] == 1e-4


@pytest.mark.parametrize(("mua", "mus", "g", "n", "d"), [
    (0.5, 4.5, 0.0, 1.0, 0.5),
    (0.01, 1.0, 0.9, 1.4, math.inf),  # the case: roulette at 0.2
])
@pytest.mark.parametrize("exit_scoring", ["expected", "all-or-none"])
def test_each_exit_scoring_with_labrig_roulette_matches_adding_doubling(mua, mus, g, n, d, exit_scoring):
    iad = pytest.importorskip("iadpython")
    d_ad = 1000.0 if math.isinf(d) else d
    sample = iad.Sample(a=mus / (mua + mus), b=(mua + mus) * d_ad, g=g, d=d_ad, n=n, n_above=1.0, n_below=1.0,
                        quad_pts=16)
    ur1, ut1, _, _ = sample.rt()
    res = simulate(Layer(mua, mus, g, n, d), photons=30_000, seed=41, exit_scoring=exit_scoring)
    ad_acc = 3e-4  # adding-doubling with 16 quadrature points (as test_montecarlo.py)
    assert abs(res.Rd + res.Rsp - ur1) < 3 * res.Rd_se + ad_acc
    assert abs(res.Tt - ut1) < 3 * res.Tt_se + ad_acc
    assert res.Rd_se < 0.004  # not vacuous


def test_published_tables_with_labrig_estimator():
    # MCML manual Table 6.1 (van de Hulst 1980) and Table 6.2 (Giovanelli 1955), as test_montecarlo.py
    slab = simulate(Layer(1.0, 9.0, 0.75, 1.0, 0.2), photons=60_000, seed=42)
    assert abs(slab.Rd - 0.09739) < 3 * slab.Rd_se and abs(slab.Tt - 0.66096) < 3 * slab.Tt_se
    semi = simulate(Layer(1.0, 9.0, 0.0, 1.5), photons=60_000, seed=43)
    assert abs(semi.Rd + semi.Rsp - 0.2600) < 3 * semi.Rd_se + 5e-5


def test_labrig_and_mcml_estimators_agree_within_their_statistics():
    lay = Layer(0.1, 10.0, 0.9, 1.4)
    kw = {"photons": 40_000, "radial_bins": 10, "r_max": 3.0}
    new = simulate(lay, seed=44, **kw)
    old = simulate(lay, seed=45, **MCML, **kw)
    assert abs(new.Rd - old.Rd) < 3 * math.hypot(new.Rd_se, old.Rd_se)
    z = (new.R_r - old.R_r) / np.hypot(new.R_r_se, old.R_r_se)
    assert np.all(np.abs(z) < 4)  # 10 bins: the largest of 10 |z| stays below 4
    assert float(np.mean(z**2)) < 2.5  # about 1 when both estimate the same profile
    # energy balance in expectation (roulette and the split exit both keep E[weight])
    assert abs(new.Rd + new.Tt + new.A + new.Rsp - 1.0) < 0.01


def test_fewer_interactions_per_photon_at_about_the_same_variance():
    # the case: MCML's roulette at 1e-4 lets packets wander ~900 interactions before ending them
    lay = Layer(0.01, 1.0, 0.9, 1.4)
    new = simulate(lay, photons=20_000, seed=46, batch_photons=1000)
    old = simulate(lay, photons=20_000, seed=47, batch_photons=1000, **MCML)
    assert new.interactions_per_photon < 0.45 * old.interactions_per_photon
    var_new = new.Rd_se**2 * new.photons
    var_old = old.Rd_se**2 * old.photons
    assert var_new < 1.35 * var_old  # so the cost to equal error falls at least 1.6 x
    # the moment standard error agrees with the spread of the 20 batches (chi^2 with 19 dof: 0.55..1.5 at 99 %)
    assert 0.5 < new.Rd_se_batches / new.Rd_se < 1.6


def test_directions_stay_unit_vectors_with_sparse_renormalization():
    # long walks (about 140 interactions a photon): the exit records' refracted directions are still unit vectors
    res = simulate(Layer(0.01, 1.0, 0.9, 1.0), photons=2000, seed=48, record=2000, batch_photons=1000)
    assert res.exits.shape[0] > 500
    assert np.allclose(np.linalg.norm(res.exits[:, 3:6], axis=1), 1.0, atol=1e-12)


def test_expected_exit_leaves_one_record_per_partial_exit_with_its_weight():
    res = simulate(Layer(1.0, 9.0, 0.75, 1.4, 0.2), photons=2000, seed=49, record=5000, batch_photons=2000)
    top = res.exits[res.exits[:, 7] > 0]
    assert top.shape[0] > 0
    assert np.sum(top[:, 6]) / res.photons == pytest.approx(res.Rd, rel=1e-12)  # records hold the scored weights


def test_next_round_sizes():
    assert mc.next_round(0, math.inf, 0.01, 10**6) == mc.ROUND_BATCHES
    # rel 0.02 after 8 batches: 8 * 4 = 32 needed, 5 % margin -> 34 - 8 = 26, but at most 4 x 8
    assert mc.next_round(8, 0.02, 0.01, 10**6) == math.ceil(1.05 * 32) - 8
    assert mc.next_round(8, 0.1, 0.01, 10**6) == 32  # growth cap
    assert mc.next_round(8, 0.0101, 0.01, 10**6) == 2  # at least two batches
    assert mc.next_round(8, 0.02, 0.01, 5) == 5  # photon cap
    assert mc.next_round(8, 0.02, 0.01, 0) == 0  # cap reached: stop
    assert mc.next_round(8, math.inf, 0.01, 10**6) == 32  # no signal yet: grow


def test_target_on_radial_profile_stops_when_reached_and_ignores_threads():
    lay = Layer(1.0, 9.0, 0.0, 1.5)
    kw = {"target_error": 0.05, "target_on": "R_r", "seed": 50, "radial_bins": 10, "r_max": 0.3}
    a = simulate(lay, threads=1, **kw)
    b = simulate(lay, threads=2, **kw)
    assert a.converged and (a.photons, a.Rd) == (b.photons, b.Rd)
    assert np.array_equal(a.R_r, b.R_r)
    assert float(np.median(a.R_r_se / a.R_r)) <= 0.05
    assert a.photons % mc.TARGET_BATCH_PHOTONS == 0
    # the rule runs little past the target: the last round was needed (a run one round shorter had not reached it)
    rd = simulate(lay, target_error=0.01, seed=51)
    assert rd.converged and rd.Rd_se / rd.Rd <= 0.01
    need = rd.photons * (rd.Rd_se / rd.Rd / 0.01) ** 2
    assert rd.photons < 1.6 * need + mc.ROUND_BATCHES * mc.TARGET_BATCH_PHOTONS


def test_bad_estimator_options_name_the_input():
    lay = Layer(1.0, 9.0, 0.75, 1.0)
    for kwargs, source in (({"roulette": (0.0, 0.1)}, "roulette threshold"),
                           ({"roulette": (0.1, 1.5)}, "roulette chance"),
                           ({"roulette": 0.1}, "roulette"),
                           ({"exit_scoring": "split"}, "exit_scoring"),
                           ({"target_on": "Tt"}, "target_on")):
        with pytest.raises(ConfigError) as err:
            simulate(lay, photons=10, **kwargs)
        assert err.value.source == source
    with pytest.raises(ConfigError, match="needs radial bins"):
        simulate(lay, target_error=0.1, target_on="R_r")
    with pytest.raises(ConfigError, match="max_photons"):
        simulate(lay, target_error=0.1, max_photons=10)


def test_a_target_out_of_reach_grows_by_the_cap_and_a_small_budget_is_kept():
    # a target of 1e-300 would ask for ~1e600 batches: the round grows by ROUND_GROWTH, no overflow
    assert mc.next_round(8, 0.02, 1e-300, 10**6) == mc.ROUND_GROWTH * 8
    # max_photons below one round of 1000-photon batches: smaller batches, the budget is not exceeded
    res = simulate([Layer(mua=0.1, mus=1.0, g=0.9, n=1.4, thickness=math.inf)], n_above=1.0, n_below=1.0,
                   target_error=1e-300, max_photons=100, seed=1)
    assert 0 < res.photons <= 100 and not res.converged
