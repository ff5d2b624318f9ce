"""labrig batch translucency on two workers: the files labrig translucency writes, a bad input reported."""

from __future__ import annotations

import numpy as np

from labrig.imageio import write_image
from labrig.ui.cli import main

OPTS = ["--mask", "all", "--basis", "default", "--source-psf", "dipole:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01",
        "--scale", "1.5", "--melanin", "1"]


def _skin(path, seed):
    """A small linear 16-bit skin-coloured image with mottled pigment (0.1 mm pixels)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:48, 0:48] / 48.0
    blot = 0.5 + 0.3 * np.sin(6 * xx + seed) * np.cos(5 * yy) + 0.05 * rng.standard_normal((48, 48))
    rgb = np.stack([0.55 - 0.08 * blot, 0.38 - 0.12 * blot, 0.30 - 0.08 * blot], axis=-1)
    write_image(str(path), np.clip(rgb, 0.01, 1.0), encoding="linear16", pixel_mm=0.1)
    return path


def test_batch_writes_what_the_command_writes_and_reports_a_bad_input(cluster, tmp_path, capsys):
    cl, _client = cluster
    imgs = [_skin(tmp_path / f"face{i}.tif", i) for i in range(3)]
    bad = tmp_path / "broken.tif"
    bad.write_bytes(b"II*\x00 this is not a TIFF")
    for p in imgs:
        assert main(["translucency", str(p), "-o", str(tmp_path / f"serial-{p.name}"), *OPTS]) == 0
    capsys.readouterr()
    out = tmp_path / "out"
    rc = main(["batch", "translucency", *map(str, imgs), str(bad), "--out-dir", str(out), *OPTS,
               "--scheduler", cl.scheduler_address])
    cap = capsys.readouterr()
    assert rc == 1  # one input failed, the others are done
    for p in imgs:
        assert (out / p.name).read_bytes() == (tmp_path / f"serial-{p.name}").read_bytes()
    assert not (out / bad.name).exists() and sorted(f.name for f in out.iterdir()) == sorted(p.name for p in imgs)
    assert f"{bad}: failed" in cap.out and "images 4/4 done, 1 failed" in cap.err and "3/4 done" in cap.err
    # an existing output is refused before any work, unless --overwrite
    assert main(["batch", "translucency", str(imgs[0]), "--out-dir", str(out), *OPTS, "--scheduler",
                 cl.scheduler_address]) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err
