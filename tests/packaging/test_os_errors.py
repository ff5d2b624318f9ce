"""A full disk, a read-only file system or a missing permission end a command with a message, not a
traceback (issue 13, item 8): OSErrors are injected where the command writes."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from labrig import imageio
from labrig.ui.cli import main


@pytest.mark.parametrize(("code", "words"), [(errno.ENOSPC, "the disk is full"),
                                             (errno.EROFS, "the file system is read-only"),
                                             (errno.EACCES, "permission denied")])
def test_translucency_output_failure_is_a_message(tmp_path, monkeypatch, capsys, code, words):
    src = tmp_path / "in.tif"
    imageio.write_image(src, np.full((32, 32, 3), 0.4), pixel_mm=0.05)
    out = tmp_path / "out.tif"

    def fail(*a, **k):
        raise OSError(code, os.strerror(code), str(out))

    monkeypatch.setattr(imageio, "write_image", fail)
    rc = main(["translucency", str(src), "-o", str(out), "--source-psf", "gaussian:sigma_mm=0.1,0.2,0.3",
               "--scale", "1.5", "--basis", "default", "--mask", "all"])
    err = capsys.readouterr().err
    assert rc == 1 and words in err and str(out) in err and "Traceback" not in err


def test_session_creation_on_a_full_disk_is_a_message(tmp_path, monkeypatch, capsys):
    import h5py

    real = h5py.File

    def full(name, mode="r", *a, **k):
        if mode == "w":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(name))
        return real(name, mode, *a, **k)

    monkeypatch.setattr(h5py, "File", full)
    rc = main(["run", "polarization-pair", "--rig", "sim", "-o", str(tmp_path / "s.h5"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "the disk is full" in err and "Traceback" not in err
