"""The archive contract, on both stores (the ``store`` fixture runs each test on HDF5 and in memory)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import xxhash

from labrig.errors import ArchiveError, InputError
from labrig.session import FORMAT_VERSION, StepRecord


def test_header_and_provenance(store):
    s = store.new()
    s = store.reopen(s)
    assert s.protocol == "pair" and s.operator == "tester"
    assert s.rig_toml.startswith("[rig]") and s.protocol_text.startswith("[protocol]")
    assert s.sim_config == "[world]\nseed = 5\n" and s.seed == 5 and s.extra == {"note": "test"}
    assert s.status == "running" and s.format_version == FORMAT_VERSION
    p = s.provenance
    assert p["protocol_sha256"] == hashlib.sha256(b"[protocol]\nname = 'pair'\n").hexdigest()
    assert p["operator"] == "tester" and p["seed"] == 5 and p["simulated"] is True
    for k in ("labrig_version", "created", "python", "numpy", "h5py", "hostname"):
        assert p[k]
    assert [r.id for r in s.steps] == ["dark", "pair", "psf"]
    assert all(r == StepRecord(r.id) for r in s.steps)
    s.close()


def test_checksum_is_xxh3_128():
    """The archive's checksums are XXH3-128: the reference vectors for "" and "abc", and a capture's checksum
    is XXH3-128 over its frames' digests (what xxh128sum prints for each frame's raw bytes)."""
    from labrig.session import array_checksum, frame_digests, frames_checksum

    # xxHash's reference vectors (XXH3_128bits, seed 0)
    assert array_checksum(np.zeros(0, np.uint8)) == "99aa06d3014798d86001c324468d497f"
    assert array_checksum(np.frombuffer(b"abc", np.uint8)) == "06b05ab6733a618578af5f94892f3950"
    f = np.arange(2 * 3 * 4, dtype=np.uint16).reshape(2, 3, 4)
    assert [d.hex() for d in frame_digests(f, workers=2)] == [xxhash.xxh3_128(x.tobytes()).hexdigest() for x in f]
    assert frames_checksum(f) == xxhash.xxh3_128(b"".join(frame_digests(f))).hexdigest()


def test_capture_roundtrip(store, mk):
    s = store.new()
    s.add_sample("P050", "phantom", concentration_pct=0.5)
    s.begin_step("dark")
    f = mk.frames(3, 12, 16)
    name = s.add_capture("dark", f, mk.per_frame(3), sample="P050", step="dark",
                         attrs={"bayer": "RGGB", "bit_depth": 12, "pixel_mm": 0.01, "flags": [True, False]})
    rgb = mk.frames(2, 8, 10, rgb=True, seed=1)
    name2 = s.add_capture("white", rgb, mk.per_frame(2), sample=None, step="dark", attrs=None)
    assert (name, name2) == ("0001_dark", "0002_white")
    s.finish_step("dark")
    s = store.reopen(s)
    (c,) = s.captures(kind="dark")
    assert c.name == "0001_dark" and c.kind == "dark" and c.sample == "P050" and c.step == "dark"
    assert c.n_frames == 3 and c.frame_shape == (12, 16)
    np.testing.assert_array_equal(c.frames, f)
    assert c.frames.dtype == np.uint16
    np.testing.assert_array_equal(c.frame(-1), f[2])
    # XXH3-128 of the per-frame XXH3-128 digests of the frame bytes, computed independently
    digests = [xxhash.xxh3_128(x.astype("<u2").tobytes()).digest() for x in f]
    assert c.checksum == xxhash.xxh3_128(b"".join(digests)).hexdigest()
    assert c.attrs == {"bayer": "RGGB", "bit_depth": 12, "pixel_mm": 0.01, "flags": [True, False]}
    pf = c.per_frame
    assert pf["exposure_s"].tolist() == [0.01, 0.02, 0.03] and pf["exposure_s"].dtype == np.float64
    assert pf["laser_on"].dtype == bool and pf["black_level"].dtype == np.int64
    assert pf["laser_line"].tolist() == ["", "", ""]
    (w,) = s.captures(kind="white")
    np.testing.assert_array_equal(w.frames, rgb)
    assert w.sample is None and w.attrs == {}
    assert [x.name for x in s.captures(step="dark")] == ["0001_dark", "0002_white"]
    assert [x.name for x in s.captures(sample="P050")] == ["0001_dark"]
    assert s.captures(kind="psf") == []
    assert s.verify() == []
    s.close()


def test_steps_lifecycle(store, mk):
    s = store.new()
    assert s.current_step is None and s.next_step == "dark"
    s.begin_step("dark")
    assert s.current_step == "dark" and s.step("dark").status == "running"
    with pytest.raises(ArchiveError, match="still running"):
        s.begin_step("pair")
    s.finish_step("dark")
    with pytest.raises(ArchiveError, match="already done"):
        s.begin_step("dark")
    with pytest.raises(ArchiveError, match="not running"):
        s.finish_step("pair")
    with pytest.raises(InputError, match="reason"):
        s.finish_step("pair", "skipped")
    s.finish_step("pair", "skipped", reason="no polarizer fitted")
    s.begin_step("psf")
    with pytest.raises(InputError):
        s.finish_step("psf", "weird")
    s.finish_step("psf", "failed", reason="laser fault")
    with pytest.raises(ArchiveError, match="not running"):
        s.finish_step("psf")
    s = store.reopen(s)
    st = {r.id: r for r in s.steps}
    assert st["dark"].status == "done" and st["dark"].started and st["dark"].finished
    assert st["pair"].status == "skipped" and st["pair"].reason == "no polarizer fitted"
    assert st["psf"].status == "failed" and st["psf"].attempts == 1
    assert s.next_step == "psf"
    s.close()


def test_rebegin_supersedes_unfinished_attempt(store, mk):
    s = store.new()
    s.begin_step("dark")
    s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark")
    s = store.reopen(s, "a")  # as after a kill: the step is still running
    assert s.current_step == "dark"
    s.begin_step("dark")
    assert s.captures() == []
    (old,) = s.captures(superseded=True)
    assert old.superseded and old.name == "0001_dark"
    n = s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark")
    assert n == "0002_dark"
    s.finish_step("dark")
    s.begin_step("pair")
    s.add_capture("pp", mk.frames(1), mk.per_frame(1), sample=None, step="pair")
    s.finish_step("pair", "failed", reason="x")
    s.begin_step("pair", keep_partial=True)
    assert [c.name for c in s.captures(step="pair")] == ["0003_pp"]
    assert s.step("pair").attempts == 2
    s = store.reopen(s)
    assert [c.name for c in s.captures()] == ["0002_dark", "0003_pp"]
    assert s.verify() == []
    s.close()


def test_capture_validation(store, mk):
    s = store.new()
    f, pf = mk.frames(2), mk.per_frame(2)
    with pytest.raises(ArchiveError, match="begin_step"):
        s.add_capture("dark", f, pf, sample=None, step="dark")
    s.begin_step("dark")
    bad = [
        (dict(frames=f.astype(np.int32)), "uint16"),
        (dict(frames=f[0]), "shape"),
        (dict(frames=np.zeros((2, 4, 4, 2), np.uint16)), "shape"),
        (dict(per_frame=pf | {"gain": [1.0]}), "one value per frame"),
        (dict(per_frame=pf | {"laser_mw": [np.inf, 0.0]}), "infinite"),
        (dict(per_frame=pf | {"exposure_s": [np.nan, 0.1]}), "NaN"),
        (dict(per_frame=pf | {"laser_line": [None, "532nm"]}), "cannot be archived"),
        (dict(attrs={"xxh3": "x"}), "set by the archive"),
        (dict(attrs={"x": float("nan")}), "finite"),
        (dict(attrs={"x": {1, 2}}), "cannot be archived"),
        (dict(kind="bad kind"), "capture kind"),
    ]
    for over, msg in bad:
        kw = dict(kind="dark", frames=f, per_frame=pf, attrs=None) | over
        with pytest.raises(InputError, match=msg):
            s.add_capture(kw["kind"], kw["frames"], kw["per_frame"], sample=None, step="dark", attrs=kw["attrs"])
    with pytest.raises(ArchiveError, match="add_sample"):
        s.add_capture("dark", f, pf, sample="nobody", step="dark")
    with pytest.raises(ArchiveError, match="no step"):
        s.add_capture("dark", f, pf, sample=None, step="nostep")
    # NaN marks "unknown" where allowed (the analyzer angle of a dark frame before homing)
    name = s.add_capture("dark", f, pf | {"polarizer_deg": [np.nan, np.nan]}, sample=None, step="dark")
    assert np.isnan(s.capture(name).per_frame["polarizer_deg"]).all()
    assert [c.name for c in s.captures(superseded=True)] == [name]  # nothing half-added by the refusals
    s.close()


def test_instruments_and_samples(store):
    s = store.new()
    s.add_instrument("camera", {"driver": "ptp", "model": "X", "serial": "123", "firmware": "1.0",
                                "port": "usb:1", "extra": {"lens": "50mm"}, "unknown": None})
    s.add_sample("P050", "phantom", concentration_pct=0.5, label="0.5 % foundation")
    s.add_sample("P050", "phantom", concentration_pct=0.5, label="0.5 % foundation")  # repeat: no-op
    with pytest.raises(ArchiveError, match="already recorded"):
        s.add_sample("P050", "phantom", concentration_pct=0.2)
    with pytest.raises(InputError):
        s.add_sample("X1", "animal")
    s = store.reopen(s)
    assert s.instruments()["camera"] == {"driver": "ptp", "model": "X", "serial": "123", "firmware": "1.0",
                                         "port": "usb:1", "extra.lens": "50mm"}
    assert s.samples() == {"P050": {"kind": "phantom", "concentration_pct": 0.5, "label": "0.5 % foundation"}}
    s.close()


def test_calibrations(store):
    s = store.new()
    assert s.calibration("polarizer") is None
    s.set_calibration("polarizer", {"parallel_deg": 1.5, "crossed_deg": 91.5, "parallel_sigma_deg": 0.1,
                                    "crossed_sigma_deg": 0.1})
    s.set_calibration("polarizer", {"parallel_deg": 2.0, "crossed_deg": 92.0, "parallel_sigma_deg": 0.1,
                                    "crossed_sigma_deg": 0.2})
    s.set_calibration("sim_state/pair", {"frames_rendered": 12})
    with pytest.raises(InputError):
        s.set_calibration("bad", {"x": float("inf")})
    s = store.reopen(s)
    assert s.calibration("polarizer") == {"parallel_deg": 2.0, "crossed_deg": 92.0, "parallel_sigma_deg": 0.1,
                                          "crossed_sigma_deg": 0.2}
    assert s.calibration("sim_state/pair") == {"frames_rendered": 12}
    assert sorted(s.calibrations()) == ["polarizer", "sim_state/pair"]
    s.close()


def test_analyses(store, mk):
    s = store.new()
    s.begin_step("psf")
    cap = s.add_capture("psf", mk.frames(2), mk.per_frame(2), sample=None, step="psf")
    r = np.linspace(0, 1, 50)
    with pytest.raises(ArchiveError, match="neither a capture"):
        s.write_analysis("psf/fit", {"r": r}, {}, sources=["9999_x"], fingerprint="f1")
    with pytest.raises(InputError, match="NaN or Inf"):
        s.write_analysis("psf/fit", {"r": r * np.nan}, {}, sources=[cap], fingerprint="f1")
    s.write_analysis("psf/fit", {"r": r, "chain": np.ones((4, 10, 2), np.float32), "ok": np.array(True)},
                     {"model": "dipole", "mu_a": 0.01}, sources=[cap], fingerprint="f1")
    s.write_analysis("psf/fit/residual", {"res": r * 0}, None, sources=["psf/fit"], fingerprint="f2")
    s.write_analysis("psf/raw", {"lp": np.array([np.nan, 1.0])}, None, sources=[cap], fingerprint="f3",
                     allow_nonfinite=True)
    s = store.reopen(s)
    arrays, attrs = s.analysis("psf/fit")
    np.testing.assert_array_equal(arrays["r"], r)
    assert arrays["chain"].dtype == np.float32 and arrays["chain"].shape == (4, 10, 2)
    assert attrs["model"] == "dipole" and attrs["sources"] == [cap] and attrs["fingerprint"] == "f1"
    assert s.find_analysis("f2") == "psf/fit/residual" and s.find_analysis("nope") is None
    assert s.analysis("nothing") is None
    assert np.isnan(s.analysis("psf/raw")[0]["lp"][0])
    assert sorted(s.analyses()) == ["psf/fit", "psf/fit/residual", "psf/raw"]
    assert s.verify() == []
    s.close()


def test_read_only_and_closed(store, mk):
    s = store.new()
    s.begin_step("dark")
    s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark")
    if store.kind == "hdf5":
        s = store.reopen(s, "r")
        for call in (lambda: s.begin_step("pair"), lambda: s.set_status("aborted", "x"),
                     lambda: s.add_sample("A", "phantom"), lambda: s.set_calibration("c", {"a": 1}),
                     lambda: s.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="dark")):
            with pytest.raises(ArchiveError, match="read-only"):
                call()
    cap = s.captures()[0]
    s.close()
    with pytest.raises(ArchiveError, match="closed"):
        _ = cap.frames
    with pytest.raises(ArchiveError, match="closed"):
        s.captures()


def test_status(store):
    s = store.new()
    with pytest.raises(InputError):
        s.set_status("finished")
    with pytest.raises(InputError, match="reason"):
        s.set_status("aborted")
    s.set_status("aborted", reason="camera lost")
    s = store.reopen(s, "a") if store.kind == "hdf5" else s
    assert s.status == "aborted" and s.status_reason == "camera lost"
    s.set_status("running")
    s.begin_step("dark")
    with pytest.raises(ArchiveError, match="still running"):
        s.set_status("complete")
    s.finish_step("dark")
    s.set_status("complete")
    s = store.reopen(s)
    assert s.status == "complete" and s.status_reason is None
    s.close()


def test_bad_header(store):
    with pytest.raises(InputError, match="unique"):
        store.new(steps=["a", "a"])
    with pytest.raises(InputError, match="step id"):
        store.new(steps=["a/b"])
    with pytest.raises(InputError, match="seed"):
        store.new(seed=1.5)
    with pytest.raises(InputError, match="extra"):
        store.new(extra={"x": float("nan")})
