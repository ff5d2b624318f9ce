"""What makes the demo fast without changing its results: fits in processes equal to serial ones, the fit
figures read the archived chain instead of fitting again, the Monte Carlo section stops at its stated target
error, and the stage timing table."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis.psf_models import get_model
from labrig.analysis.psf_profile import RadialProfile
from labrig.psf_archive import FitJob, run_fit, write_fit
from labrig.session import MemorySession
from labrig.ui import demo

R = np.geomspace(0.1, 8.0, 30)


def _job(k: int) -> FitJob:
    model = get_model("dipole", n=1.4)
    rng = np.random.default_rng(k)
    true = 5e3 * model.profile(R, np.array([0.03 + 0.01 * k, 1.2]))
    sig = 0.02 * true + 1e-4 * true.max()
    prof = RadialProfile(r_mm=R, value=true + sig * rng.standard_normal(R.size), sigma=sig,
                         n_pixels=np.full(R.size, 20), channel="G")
    arrays = {"r_mm": prof.r_mm, "value": prof.value, "sigma": prof.sigma, "n_pixels": prof.n_pixels.astype(np.int64),
              "r_sd_mm": np.zeros_like(R)}
    return FitJob(capture=f"psf_{k}", channel="G", where=f"psf/psf_{k}/G/dipole", fingerprint=f"{k:064x}",
                  model="dipole", settings={"n": 1.4}, amplitude="free", seed=0, max_steps=4000, nwalkers=32,
                  profile=prof, profile_arrays=arrays, sources=[], centre=(10.0, 10.0), pixel_mm=0.05,
                  has_variance=False, flat_capture=None)


@pytest.mark.slow
def test_fits_in_two_processes_equal_the_serial_fits():
    jobs = [_job(k) for k in range(3)]
    serial = demo.run_fits(jobs, workers=1)
    pooled = demo.run_fits(jobs, workers=2)
    assert len(pooled) == 3
    for (ja, a), (jb, b) in zip(serial, pooled, strict=True):
        assert ja.capture == jb.capture  # in the order given
        assert np.array_equal(a.fit.chain, b.fit.chain)  # same seed, same profile: the same chain, bit for bit
        assert a.fit.params == b.fit.params


def test_the_archived_fit_is_what_the_figures_read_of_the_fit_itself():
    job = _job(1)
    outcome = run_fit(job)
    s = MemorySession(protocol="demo", protocol_text="", operator="test", rig_toml="", steps=["s"])
    write_fit(s, job, outcome)
    arrays, attrs = s.analysis(job.where)
    got, fit = demo.archived_fit(arrays, attrs), outcome.fit
    assert got.model == fit.model and got.param_names == fit.param_names
    assert np.array_equal(got.chain, fit.chain)
    assert np.allclose(got.median, fit.median, rtol=0, atol=0)
    assert got.params == fit.params and got.derived == fit.derived
    assert got.checks.line() == fit.checks.line() and got.checks.warnings == fit.checks.warnings
    from labrig.ui.figures_psf import corner_figure, profile_figure

    # the figures draw from it (predict draws the chain with its own fixed seed, so equal chains give equal bands)
    assert profile_figure(job.profile, got, get_model("dipole", n=1.4)) is not None
    assert corner_figure(got) is not None


def test_timing_table_lists_every_stage_with_its_share_and_the_total():
    text = demo.timing_table({"capture": 3.0, "fits": 1.0})
    lines = text.splitlines()
    assert lines[1].split() == ["capture", "3.0", "75.0%"]
    assert lines[2].split() == ["fits", "1.0", "25.0%"]
    assert lines[-1].split() == ["total", "4.0"]


@pytest.mark.slow
def test_monte_carlo_images_stop_at_the_target_error():
    from labrig.sim.mc_experiment import MUA, G, N, run_experiment
    from labrig.sim.mc_phantom import render_phantom, wrinkle_cuts
    from labrig.sim.montecarlo import Layer
    from labrig.ui.phantoms_report import photons_text

    target, cap = 0.08, 60_000
    res = run_experiment(photons=cap, psf_photons=5_000, musp=(2.5, 0.5), target_error=target,
                         batch_photons=625)

    for k, (sp, name) in enumerate(zip((2.5, 0.5), res.names, strict=True)):
        img, n = res.images[name], res.image_photons[name]
        assert n < cap and n % 10_000 == 0  # whole rounds of 16 x 625 photons, fewer than the cap
        assert float(np.median(res.image_se[name] / img)) <= target
        # stopping is only where the same batches end: a fixed run of n photons gives the same image
        fixed = render_phantom(Layer(mua=MUA, mus=sp / (1 - G), g=G, n=N), wrinkle_cuts(6.4), 0.1, (8, 64), n,
                               seed=k, batch_photons=625)
        assert np.array_equal(np.asarray(fixed), img)
    text = photons_text(res)
    assert "8 %" in text and "5000 photons per PSF" in text


def test_alongside_returns_the_call_result_and_stop_ends_a_running_call():
    import math
    import time

    assert demo.Alongside(math.factorial, 10).result() == 3628800
    t0 = time.perf_counter()
    running = demo.Alongside(time.sleep, 60)
    running.stop()
    assert time.perf_counter() - t0 < 30  # ended, not waited for



@pytest.mark.slow
def test_the_demo_fits_make_their_profiles_where_they_fit_and_record_what_fit_session_does(tmp_path, monkeypatch):
    # demo.fit plans with defer=True (run_fit makes the profile, in the fit's process); the records are those of
    # fit_session's in-process profiles: the same fingerprints, profiles and chains
    import shutil

    from _labrig_testing.batch_sessions import make_psf_session

    import labrig.psf_archive as pa
    from labrig.session import open_session

    src = make_psf_session(tmp_path / "src.h5", 1)
    a, b = tmp_path / "demo.h5", tmp_path / "serial.h5"
    shutil.copy(src, a)
    shutil.copy(src, b)
    deferred, plan = [], pa.plan_fits

    def spy(*args, **kw):
        deferred.append(kw.get("defer", False))
        return plan(*args, **kw)

    monkeypatch.setattr(pa, "plan_fits", spy)
    demo.fit(a, seed=0, workers=1)
    assert deferred and all(deferred)
    monkeypatch.setattr(pa, "plan_fits", plan)
    pa.fit_session(str(b), model="mc", settings=demo.SAMPLE_OPTICS["phantom"], seed=0)
    with open_session(a) as sa, open_session(b) as sb:
        assert sa.analyses() == sb.analyses() and sa.analyses()
        for where in sa.analyses():
            (arr_a, att_a), (arr_b, att_b) = sa.analysis(where), sb.analysis(where)
            assert att_a["fingerprint"] == att_b["fingerprint"]
            assert sorted(arr_a) == sorted(arr_b)
            for k in arr_a:
                np.testing.assert_array_equal(arr_a[k], arr_b[k])
