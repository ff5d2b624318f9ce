"""Every CLI entry point that reads a file or a number: bad values end in a labrig error that names the input,
or a usage error, never a traceback (issue 13, item 8). Property-based: hypothesis draws the bad values."""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labrig.cli import main

# derandomized: the same examples on every run, so that CI is repeatable (a run once drew 2.2e-309 for
# --pixel-mm, which overflowed the transfer function: such values are listed explicitly below)
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def run(argv: list[str]) -> tuple[int, str]:
    """Exit code and everything printed (verify reports damage on stdout, errors go to stderr)."""
    out = io.StringIO()
    with contextlib.redirect_stderr(out), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            rc = int(exc.code or 0)
    return rc, out.getvalue()


# a command line, with {} where the damaged file goes, and the suffix that file has
FILE_COMMANDS = [
    (["verify", "{}"], ".h5"),
    (["inspect", "{}"], ".h5"),
    (["salvage", "{}"], ".h5"),
    (["fit-psf", "--profile", "{}", "--model", "dipole"], ".csv"),
    (["run", "{}", "--rig", "sim", "--dry-run"], ".toml"),
    (["run", "polarization-pair", "--rig", "{}", "--dry-run"], ".toml"),
    (["translucency", "{}", "-o", "OUT", "--scale", "2", "--pixel-mm", "0.1", "--method", "plain", "--mask", "all"],
     ".png"),
    (["translucency", "{}", "-o", "OUT", "--scale", "2", "--pixel-mm", "0.1", "--method", "plain", "--mask", "all"],
     ".tif"),
]


@pytest.mark.parametrize(("argv", "suffix"), FILE_COMMANDS, ids=lambda v: v if isinstance(v, str) else v[0])
@SETTINGS
@given(content=st.one_of(st.binary(max_size=600), st.text(max_size=300).map(str.encode)))
def test_a_damaged_input_file_is_a_named_error(argv, suffix, content):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"input{suffix}"
        path.write_bytes(content)
        args = [a.replace("{}", str(path)).replace("OUT", str(Path(tmp) / "out.tif")) for a in argv]
        rc, err = run(args)
        assert "Traceback" not in err
        assert rc in (1, 2), (rc, err)
        assert str(path) in err or path.name in err or "input" in err, err


NUMBER_OPTIONS = [
    ["fit-psf", "--profile", "P.csv", "--model", "dipole", "--seed", "{}"],
    ["fit-psf", "--profile", "P.csv", "--model", "dipole", "--max-steps", "{}"],
    ["fit-psf", "--profile", "P.csv", "--model", "dipole", "--nwalkers", "{}"],
    ["sim", "mc", "--mua", "0.1", "--mus", "1", "--g", "0.9", "--n", "1.4", "--photons", "{}"],
    ["translucency", "IMG", "-o", "OUT", "--method", "plain", "--mask", "all", "--source-psf",
     "gaussian:sigma_mm=0.1,0.2,0.3", "--pixel-mm", "0.1", "--scale", "{}"],
    ["translucency", "IMG", "-o", "OUT", "--method", "plain", "--mask", "all", "--source-psf",
     "gaussian:sigma_mm=0.1,0.2,0.3", "--scale", "2", "--pixel-mm", "{}"],
]
BAD_NUMBERS = st.one_of(st.sampled_from(["0", "-1", "nan", "inf", "-inf", "1e30", "abc", "", "1_0", "0x10",
                                         "١٢", "-0", "1e-400", "2.225073858507203e-309", "5e-324",
                                         "1e308", "1e-12"]),
                        st.integers(max_value=0).map(str), st.floats(allow_nan=True).map(repr))


@pytest.mark.parametrize("argv", NUMBER_OPTIONS, ids=lambda v: f"{v[0]}{v[v.index('{}') - 1]}")
@SETTINGS
@given(value=BAD_NUMBERS)
def test_an_impossible_number_is_a_named_error(argv, value):
    with tempfile.TemporaryDirectory() as tmp:
        img = Path(tmp) / "in.tif"
        from labrig import imageio

        imageio.write_image(img, __import__("numpy").full((8, 8, 3), 0.4), pixel_mm=0.1)
        csv = Path(tmp) / "p.csv"
        csv.write_text("r_mm,intensity,sigma\n" + "".join(f"{0.1 * k},{1.0 / k},0.01\n" for k in range(1, 9)))
        args = [a.replace("{}", value).replace("IMG", str(img)).replace("OUT", str(Path(tmp) / "o.tif"))
                .replace("P.csv", str(csv)) for a in argv]
        option = argv[argv.index("{}") - 1]
        rc, err = run(args)
        assert "Traceback" not in err
        if rc == 0:  # a value the option accepts (e.g. a large scale) did the job: fine
            return
        if argv[0] == "fit-psf" and rc == 3:  # it fitted and said the fit failed its checks (fit-psf --help)
            return
        assert rc in (1, 2), (rc, err)
        assert option in err or option.lstrip("-") in err, err
