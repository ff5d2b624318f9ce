"""Flipped bytes anywhere in a session file: detected, or harmless; never a traceback (issue 13, item 4).

A consolidated session is damaged one byte at a time at seeded random offsets (metadata and data alike).
For each damaged copy: ``labrig verify`` and ``labrig inspect`` end with 0 or 1 and no exception, opening it
raises nothing but ArchiveError, and when verify says OK everything a reader sees (header, steps, samples,
calibrations, capture metadata, frames, per-frame data, analyses) equals the undamaged file's: a flip that
changes a value a reader sees is always reported. A flip in unused space changes nothing and need not be.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from labrig.session import create_session, open_session

N_FLIPS = 300
CHILD = Path(__file__).parent / "_flip_child.py"


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("flip") / "s.h5"
    rng = np.random.default_rng(3)
    s = create_session(path, protocol="p", protocol_text="[protocol]\nname='p'\n", operator="op",
                       rig_toml="[rig]\npixel_mm = 0.05\n", steps=["a", "b"], seed=7, extra={"k": "v"})
    s.add_instrument("cam", {"model": "SIM", "serial": "123"})
    s.add_sample("P1", "phantom", label="0.5 mm", mua=[0.1, 0.2, 0.3])
    s.begin_step("a")
    pf = {"exposure_s": [0.01, 0.02], "gain": [1.0, 1.0], "laser_line": ["", "red"], "laser_on": [False, True]}
    s.add_capture("psf", rng.integers(0, 4096, (2, 16, 20), dtype=np.uint16), pf, sample="P1", step="a",
                  attrs={"line": "red", "spot_mm": [1.0, 2.0]})
    s.finish_step("a")
    s.set_calibration("polarizer", {"parallel_deg": 1.5, "crossed_deg": 91.5})
    s.write_analysis("fit/P1", {"x": np.linspace(0, 1, 7)}, {"model": "dipole"}, sources=["0001_psf"],
                     fingerprint="fp1")
    s.close()
    return path


def test_metadata_digests_are_written_and_checked(session_file, tmp_path):
    with h5py.File(session_file, "r") as f:
        assert f.id.get_create_plist().get_version()[0] >= 2  # HDF5 1.10+ superblock: metadata checksums
        assert "labrig_meta_xxh3" in f["session/samples/P1"].attrs
    copy = tmp_path / "c.h5"
    shutil.copyfile(session_file, copy)
    with h5py.File(copy, "a") as f:  # a value changed behind the archive's back (the global heap has no CRC)
        f["session/samples/P1"].attrs["label"] = "0.6 mm"
    with open_session(copy) as s:
        assert any(p.where == "/session/samples/P1" and "digest" in p.message for p in s.verify())


def test_every_flip_is_reported_or_harmless(session_file):
    # In a child with a time limit: a damaged file must not hang a reader either (a flipped length in HDF5's
    # global heap once sent it into a loop that never returned; strings are now fixed-length).
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    try:
        done = subprocess.run([sys.executable, str(CHILD), str(session_file), str(N_FLIPS), "20261218"],
                              capture_output=True, text=True, timeout=300, env=env)
    except subprocess.TimeoutExpired as err:
        out = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
        pytest.fail(f"a reader hung on a damaged copy: last {out.splitlines()[-1:]}")
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    tally = json.loads(done.stdout.splitlines()[-1])
    assert tally["detected"] + tally["refused"] > 0 and sum(tally.values()) == N_FLIPS, tally
