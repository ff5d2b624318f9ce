"""labrig batch fit-psf on a LocalCluster of two workers: the serial fits' numbers, a worker killed mid-run, a
session open elsewhere, a bad file among good ones."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time

import pytest
from _labrig_testing.batch_sessions import FIT, make_psf_session

from labrig.batch import fit_sessions
from labrig.psf_archive import fit_session
from labrig.session import open_session
from labrig.ui.cli import main


def _fits(path):
    """Every PSF analysis of a session: path -> (medians and intervals, chain, profile)."""
    out = {}
    with open_session(path) as s:
        for a in s.analyses():
            if not a.startswith("psf/"):
                continue
            arrays, attrs = s.analysis(a)
            nums = {k: v for k, v in attrs.items() if k.endswith(("_median", "_ci95", "_ci68"))}
            out[a] = (json.dumps(nums, sort_keys=True, default=str), arrays["chain"].tobytes(),
                      arrays["value"].tobytes())
        assert not s.verify()
    return out


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """Four sessions and their serial fits (labrig.psf_archive.fit_session, as labrig fit-psf SESSION.h5)."""
    d = tmp_path_factory.mktemp("serial")
    fresh, fitted = [], {}
    for i in range(4):
        p = make_psf_session(d / f"s{i}.h5", i, mua=0.03 + 0.01 * i)
        fresh.append(d / f"fresh{i}.h5")
        shutil.copy(p, fresh[-1])
        fit_session(str(p), **FIT)
        fitted[i] = _fits(p)
    return fresh, fitted


def _copies(serial, tmp_path, n=4):
    fresh, _ = serial
    out = []
    for i in range(n):
        out.append(tmp_path / f"s{i}.h5")
        shutil.copy(fresh[i], out[-1])
    return out


def test_equal_to_serial_and_fingerprints_hold_across_batches(serial, cluster, tmp_path):
    _cl, client = cluster
    paths = _copies(serial, tmp_path)
    out = fit_sessions(client, [str(p) for p in paths], **FIT)
    assert [s["status"] for s in out["sessions"]] == ["done"] * 4 and out["fits"] == 8 and out["failed"] == 0
    for i, p in enumerate(paths):
        assert _fits(p) == serial[1][i]  # the same numbers and chains, bit for bit
        assert [f["channel"] for f in out["sessions"][i]["fitted"]] == ["G", "R"]  # the serial order
    again = fit_sessions(client, [str(p) for p in paths], **FIT)  # a second batch skips them all
    assert again["fits"] == 0 and all(len(s["skipped"]) == 2 and not s["fitted"] for s in again["sessions"])
    assert fit_session(str(paths[0]), **FIT)["fitted"] == []  # and so does the serial command
    changed = fit_sessions(client, [str(paths[1])], **{**FIT, "seed": 4})  # another seed is another fit
    assert changed["fits"] == 2
    textured = fit_sessions(client, [str(paths[2])], **{**FIT, "texture": "on"})  # the texture mode reaches the fits
    assert textured["fits"] == 2 and fit_session(str(paths[2]), **{**FIT, "texture": "on"})["fitted"] == []


@pytest.mark.parametrize("opts", [{}, {"texture": "on"}, {"flat": True}, {"gain_e_per_count": None, "flat": True}])
def test_deferred_profiles_are_the_ones_made_beside_the_session(tmp_path, opts):
    """plan_fits(defer=True), as batches plan: the worker's profile (make_profile) is the one the session's own
    process makes, bit for bit, with the same sources; and run_fit + write_fit record the serial fit."""
    import numpy as np

    from labrig.psf_archive import FitJob, make_profile, plan_fits, run_fit, write_fit

    p = make_psf_session(tmp_path / "d.h5", 5, flat=bool(opts.get("flat")))
    q = tmp_path / "q.h5"
    shutil.copy(p, q)
    kw = {k: v for k, v in opts.items() if k != "flat"}
    with open_session(p, "a") as s:
        if opts.get("flat"):
            kw["flat_capture"] = s.captures(kind="flat")[0].name
        now = list(plan_fits(s, **FIT, **kw))
        later = list(plan_fits(s, **FIT, **kw, defer=True))
    assert len(now) == len(later) == 2 and all(isinstance(j, FitJob) for j in now + later)
    for a, b in zip(now, later, strict=True):
        assert b.profile is None and b.work is not None and (b.fingerprint, b.sources) == (a.fingerprint, a.sources)
        made = make_profile(b.work)
        assert made["centre"] == a.centre and made["has_variance"] == a.has_variance
        assert made["profile_arrays"].keys() == a.profile_arrays.keys()
        for k, v in a.profile_arrays.items():
            assert np.array_equal(made["profile_arrays"][k], v), k
    fit_session(str(q), **FIT, **kw)
    with open_session(p, "a") as s:
        for b in later:
            write_fit(s, b, run_fit(b))
    assert _fits(p) == _fits(q)


def _two_captures_sharing_darks(path):
    """Two bracketed PSF captures of one sample (lines lighting R and G) that name the same three darks, as the
    rig's psf-spot session has its laser lines share the darks of their common exposures."""
    import numpy as np

    from labrig.analysis.psf_models import get_model
    from labrig.session import create_session

    rng = np.random.default_rng(7)
    h = w = 48
    p_mm, black, white, k_e = 0.06, 64.0, 4095.0, 5.0
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    rr = np.hypot(xx - w / 2 + 0.2, yy - h / 2 - 0.3) * p_mm
    lit = 3e8 * get_model("dipole", n=1.4).profile(rr.ravel(), (0.05, 1.5)).reshape(h, w) * p_mm**2
    t = [1e-3, 1e-2, 1e-1]
    s = create_session(path, protocol="psf-spot", protocol_text="", operator="test", rig_toml="", steps=["psf"],
                       durable=False)
    with s:
        s.add_sample("P1", "phantom")
        s.begin_step("psf")
        levels = {"gain": [1.0], "black_level": [black], "white_level": [white], "timestamp": [0.0]}
        darks = [s.add_capture("dark", np.clip(np.rint(black + rng.normal(0, 0.5, (1, h, w))), 0, white)
                               .astype(np.uint16), {"exposure_s": [ti], **levels}, sample=None, step="psf")
                 for ti in t]
        for ch in ("R", "G"):
            e = np.stack([lit * ti * k_e for ti in t])
            frames = np.clip(np.rint((e + rng.normal(0, 1, e.shape) * np.sqrt(e + 2.5**2)) / k_e + black), 0, white)
            s.add_capture("psf", frames.astype(np.uint16), {"exposure_s": t, **{k: v * 3 for k, v in levels.items()},
                                                            "dark": darks},
                          sample="P1", step="psf", attrs={"bayer": "RGGB", "pixel_mm": p_mm, "channels": [ch]})
        s.set_calibration("camera", {"e_per_count": k_e, "read_noise_e": 2.5})
        s.finish_step("psf")
    return path


@pytest.mark.parametrize("defer", [True, False])
def test_a_dark_shared_by_captures_is_read_once(tmp_path, defer):
    """plan_fits reads each dark capture once for all the session's captures that name it (before, once per
    capture: the client's reading of a rig-size session went over 20 dark frames for 9 darks)."""
    from labrig.psf_archive import FitJob, plan_fits

    p = _two_captures_sharing_darks(tmp_path / "two.h5")
    with open_session(p, "a") as s:
        darks = {c.name for c in s.captures(kind="dark")}
        reads = []
        real = s.capture

        def counted(name, *a, **kw):
            reads.append(name)
            return real(name, *a, **kw)

        s.capture = counted
        jobs = [j for j in plan_fits(s, **FIT, defer=defer) if isinstance(j, FitJob)]
    assert len(jobs) == 2 and len(darks) == 3
    assert sorted(r for r in reads if r in darks) == sorted(darks)  # each once
    if defer:  # the two jobs carry the same arrays
        a, b = (j.work.frames for j in jobs)
        assert a.dark_names == b.dark_names and all(a.dark_frames[d] is b.dark_frames[d] for d in a.dark_names)


def test_a_worker_killed_mid_run_has_its_tasks_retried(serial, cluster, tmp_path):
    cl, client = cluster
    client.wait_for_workers(2, timeout=60)
    paths = _copies(serial, tmp_path)
    pids = client.run(os.getpid)
    killed = []

    def kill_one_busy_worker():
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            busy = [w for w, keys in client.processing().items() if any(str(k).startswith("fit-") for k in keys)]
            if busy:
                time.sleep(0.15)  # into the fit
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed.append(busy[0])
                return
            time.sleep(0.01)

    t = threading.Thread(target=kill_one_busy_worker)
    t.start()
    out = fit_sessions(client, [str(p) for p in paths], **FIT)
    t.join()
    assert killed, "no worker was busy to kill"
    assert out["failed"] == 0 and [s["status"] for s in out["sessions"]] == ["done"] * 4
    for i, p in enumerate(paths):
        assert _fits(p) == serial[1][i]  # each fit recorded once, complete, with the serial numbers
        with open_session(p) as s:
            assert len([a for a in s.analyses() if a.startswith("psf/")]) == 2
    client.wait_for_workers(2, timeout=60)  # the nanny restarted it


def test_locked_session_and_bad_files_are_reported_and_the_rest_done(serial, cluster, tmp_path, capsys):
    cl, _client = cluster
    a, b = _copies(serial, tmp_path, n=2)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not a session at all")
    no_psf = tmp_path / "empty.h5"
    from labrig.session import create_session

    create_session(no_psf, protocol="t", protocol_text="", operator="t", rig_toml="", steps=[]).close()
    held = open_session(a, "a")  # open elsewhere: its lock is taken
    try:
        rc = main(["batch", "fit-psf", str(a), str(bad), str(no_psf), str(b), "--scheduler", cl.scheduler_address,
                   "--model", "dipole", "--n", "1.4", "--seed", "3", "--nwalkers", "16", "--max-steps", "600",
                   "--accept-warnings"])
    finally:
        held.close()
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert rc == 1
    status = {os.path.basename(s["session"]): (s["status"], s.get("error") or "") for s in out["sessions"]}
    assert status["s0.h5"][0] == "locked" and "open for writing" in status["s0.h5"][1]
    assert status["bad.h5"][0] == "bad" and "cannot be opened as HDF5" in status["bad.h5"][1]
    assert status["empty.h5"][0] == "bad" and "no PSF captures" in status["empty.h5"][1]
    assert status["s1.h5"] == ("done", "")
    assert "s0.h5: locked" in cap.err and "bad.h5: bad" in cap.err and "PSF fits 2/2 done" in cap.err
    with open_session(a) as s:  # the locked session was not touched
        assert not [x for x in s.analyses() if x.startswith("psf/")]
    assert _fits(b) == serial[1][1]


def test_samples_and_the_white_calibration_reach_every_session(serial, cluster, tmp_path):
    """--samples and --white-reflectance go to each session's fits as fit_session takes them: a sample that is
    not there is each session's error, and a calibration a session cannot give (no PSF capture of the white standard) is
    that session's error, named, the others done."""
    _, client = cluster
    paths = [str(p) for p in _copies(serial, tmp_path, n=2)]
    none = fit_sessions(client, paths, **FIT, samples=["no-such-sample"])  # as fit_session: an error, named
    assert [s["status"] for s in none["sessions"]] == ["bad", "bad"] and none["fits"] == 0
    assert all("no-such-sample" in s["error"] for s in none["sessions"])
    some = fit_sessions(client, paths, **FIT, samples=["P1"])
    assert some["fits"] == sum(len(s["fitted"]) for s in some["sessions"]) > 0
    fixed = {k: v for k, v in FIT.items() if k != "amplitude"}
    (tmp_path / "cal").mkdir()
    one = [str(p) for p in _copies(serial, tmp_path / "cal", n=1)]
    cal = fit_sessions(client, one, **fixed, amplitude="prior", white_reflectance=0.99, white_reflectance_sd=0.01)
    (only,) = cal["sessions"]
    assert only["status"] != "done" and "white" in json.dumps(only).lower()


def test_the_texture_option_reaches_the_fits(serial, cluster, tmp_path, capsys):
    # labrig batch fit-psf took --texture from fit-psf's options and dropped it (the fits used "auto")
    cl, _client = cluster
    (a,) = _copies(serial, tmp_path, n=1)
    rc = main(["batch", "fit-psf", str(a), "--scheduler", cl.scheduler_address, "--model", "dipole", "--n", "1.4",
               "--seed", "3",
               "--nwalkers", "16", "--max-steps", "600", "--accept-warnings", "--texture", "on"])
    capsys.readouterr()
    assert rc == 0
    with open_session(a) as s:
        modes = {s.analysis(x)[1]["covariance"] for x in s.analyses() if x.startswith("psf/")}
    assert modes == {"full"}, modes
