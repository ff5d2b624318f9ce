"""Every CLI entry point that reads a file or a number: bad values end in a labrig error that names the input,
or a usage error, never a traceback (issue 13, item 8). Property-based: hypothesis draws the bad values."""

from __future__ import annotations

import contextlib
import io
import math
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
    (["devices", "--rig", "{}"], ".toml"),
    (["demo", "--rig", "{}", "-o", "OUT", "--no-mc", "--no-progress"], ".toml"),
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


# --- entry points whose work is long or never ends (the demo, a served device, the Monte Carlo phantoms): the
# work itself is replaced by a stub that raises Reached, so that a value the options accept ends the test there;
# a value they refuse must be refused before anything is written.


class Reached(Exception):
    """The command got past its argument checks to the (stubbed) work."""


def _reach(*args, **kwargs):
    """The stub of the work: the values that got through are checked against their consumer first (numpy's
    SeedSequence takes any non-negative integer, the Monte Carlo at least one photon)."""
    import numpy as np

    if "seed" in kwargs:
        np.random.SeedSequence(kwargs["seed"])
    if "photons" in kwargs:
        assert isinstance(kwargs["photons"], int) and kwargs["photons"] >= 1, kwargs
    raise Reached


STUBBED = [
    (["demo", "-o", "OUT", "--no-mc", "--no-progress", "--seed", "{}"], "labrig.ui.demo.run_demo"),
    (["demo", "--rig", "{}", "-o", "OUT", "--no-mc", "--no-progress"], "labrig.ui.demo.run_demo"),
    (["demo", "-o", "{}", "--no-mc", "--no-progress"], "labrig.ui.demo.run_demo"),
    (["sim", "serve", "obis", "--wavelength", "{}"], "labrig.sim._serial_host.PtyServer"),
    (["sim", "serve", "obis", "--max-mw", "{}"], "labrig.sim._serial_host.PtyServer"),
    (["sim", "serve", "elliptec", "--pulses", "{}"], "labrig.sim._serial_host.PtyServer"),
    (["sim", "serve", "elliptec", "--bus", "{}"], "labrig.sim._serial_host.PtyServer"),
    (["sim", "serve", "elliptec", "--serial", "{}"], "labrig.sim._serial_host.PtyServer"),
    (["sim", "serve", "obis", "--faults", "{}"], "labrig.sim._serial_host.PtyServer"),
    (["sim", "phantoms", "-o", "OUT", "--photons", "{}"], "labrig.ui.phantoms_report.report_section"),
    (["sim", "phantoms", "-o", "OUT", "--seed", "{}"], "labrig.ui.phantoms_report.report_section"),
]
BAD_STRINGS = st.one_of(BAD_NUMBERS, st.sampled_from(["", " ", "a,b", "0:", ":ELL14", "0:ELL14,0:ELL14", "G:ELL14",
                                                       "0:ell14", "1234567", "123456789", "12345678,", "\x00",
                                                       "nope", "../etc"]),
                        st.text(max_size=20).filter(lambda t: "\x00" not in t))


@pytest.mark.parametrize(("argv", "stub"), STUBBED, ids=lambda v: v if isinstance(v, str) else "-".join(v[:3]))
@SETTINGS
@given(value=BAD_STRINGS)
def test_long_running_commands_refuse_bad_values_before_any_work(argv, stub, value):
    from unittest import mock

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        args = [a.replace("{}", value).replace("OUT", str(out)) for a in argv]
        option = argv[argv.index("{}") - 1]
        with mock.patch(stub, _reach):
            try:
                rc, err = run(args)
            except Reached:
                return  # a value the options accept: the command went on to its work
        assert "Traceback" not in err
        assert rc in (1, 2), (rc, err)
        assert option in err or option.lstrip("-") in err or "rig" in err, err
        assert not out.exists(), "written before the arguments were checked"


MC_BASE = ["sim", "mc", "--mua", "0.1", "--mus", "1", "--g", "0.9", "--n", "1.4", "--json"]
MC_OPTIONS = {  # option -> the other options it needs
    "--mua": ["--photons", "40"], "--mus": ["--photons", "40"], "--g": ["--photons", "40"],
    "--n": ["--photons", "40"], "--thickness": ["--photons", "40"], "--seed": ["--photons", "40"],
    "--threads": ["--photons", "40"], "--radial-bins": ["--photons", "40", "--r-max", "1"],
    "--r-max": ["--photons", "40", "--radial-bins", "4"], "--target-error": ["--max-photons", "100"],
    "--max-photons": ["--target-error", "0.5"],
}


@pytest.mark.parametrize("option", sorted(MC_OPTIONS))
@SETTINGS
@given(value=BAD_NUMBERS)
def test_sim_mc_options_refuse_impossible_numbers(option, value):
    base = [a for a in MC_BASE]
    if option in base:  # replace the default value of the option under test
        i = base.index(option)
        del base[i:i + 2]
    rc, err = run(base + MC_OPTIONS[option] + [option, value])
    assert "Traceback" not in err
    if rc == 0:  # a value the option accepts: a finite result came out
        import json

        res = json.loads(err)
        assert all(math.isfinite(v) for v in (res["Rd"], res["Tt"])), res
        return
    assert rc in (1, 2), (rc, err)
    assert option in err or option.lstrip("-") in err, err


def test_sim_serve_reads_a_damaged_world_config_as_a_named_error() -> None:
    """The world file of `labrig sim serve --world-config` (binary, not UTF-8, not TOML, wrong values)."""
    from unittest import mock

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "world.toml"
        for content in (b"\x00\x01\x02", b"\xff\xfe caf\xe9", b"[sensor\nwidth = 3", b"[sensor]\nwidth = -3\n",
                        b"[sensor]\nbit_depth = 13\n", b"[nonsense]\nx = 1\n", b"seed = \"abc\"\n"):
            path.write_bytes(content)
            with mock.patch("labrig.sim._serial_host.PtyServer", _reach):
                try:
                    rc, err = run(["sim", "serve", "obis", "--world-config", str(path)])
                except Reached:
                    raise AssertionError(f"served a world from {content!r}") from None
            assert "Traceback" not in err and rc == 1 and str(path) in err, (content, err)
