"""``labrig sim mc``: Monte Carlo photon transport from the command line (glued in labrig/commands/sim.py).

Example::

    labrig sim mc --mua 1 --mus 9 --g 0.75 --n 1 --thickness 0.2 --photons 100000 --json

prints ``{"Rd": ..., "Rd_se": ..., "Rsp": ..., "Tt": ..., "Tt_se": ..., "photons": ..., "seconds": ...}`` and,
with ``--radial-bins N --r-max MM``, ``r_mm`` (bin centres, mm) and ``R_r`` (1/mm^2). Importing this module is
cheap (numba is imported only when the command runs).

The estimator (docs/physics.md section 6) is labrig's by default; ``--mcml-estimator`` (or ``--roulette`` and
``--exit-scoring`` one by one) gives MCML's, as ``simulate(roulette=MCML_ROULETTE, exit_scoring="all-or-none")``
does. ``--target-on R_r`` stops ``--target-error`` on the median relative standard error over R(r)'s bins::

    labrig sim mc --mua 0.01 --mus 1 --g 0.9 --n 1.4 --target-error 0.02 --target-on R_r \
        --radial-bins 20 --r-max 27.3 --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from labrig.argtypes import float_in, int_in
from labrig.errors import ConfigError


def roulette_pair(text: str) -> tuple[float, float] | str:
    """``--roulette``: ``THRESHOLD,CHANCE`` (each in (0, 1]) or ``mcml`` (MCML's 1e-4,0.1, resolved in run)."""
    if text.strip().lower() == "mcml":
        return "mcml"
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not THRESHOLD,CHANCE (two numbers, e.g. 1e-4,0.1) or mcml")
    out = []
    for what, part in zip(("weight threshold", "survival chance"), parts, strict=True):
        try:
            v = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part.strip()!r} is not a number (the roulette's {what})") from None
        if not (math.isfinite(v) and 0.0 < v <= 1.0):
            raise argparse.ArgumentTypeError(f"the roulette's {what} must be in (0, 1], got {part.strip()}")
        out.append(v)
    return out[0], out[1]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``labrig sim mc`` options to ``parser``."""
    parser.add_argument("--mua", type=float, required=True, help="absorption coefficient, 1/mm")
    parser.add_argument("--mus", type=float, required=True, help="scattering coefficient, 1/mm")
    parser.add_argument("--g", type=float, required=True, help="Henyey-Greenstein anisotropy, -1 < g < 1")
    parser.add_argument("--n", type=float, required=True, help="refractive index of the medium (ambient is 1)")
    parser.add_argument("--thickness", type=float, default=None,
                        help="slab thickness, mm (omit for a semi-infinite medium)")
    budget = parser.add_mutually_exclusive_group(required=True)
    budget.add_argument("--photons", type=int_in(1, 10**12, "photons to launch"), default=None,
                        help="photons to launch")
    budget.add_argument("--target-error", type=float, default=None,
                        help="stop when the relative standard error of Rd is at most this (e.g. 0.01)")
    parser.add_argument("--max-photons", type=int_in(1, 10**12, "photons"), default=None,
                        help="upper bound on photons with --target-error (default 5e7)")
    parser.add_argument("--seed", type=int_in(0, 2**63 - 1, "a non-negative seed"), default=0,
                        help="master seed (non-negative integer)")
    parser.add_argument("--radial-bins", type=int_in(0, 100_000, "radial bins"), default=0,
                        help="number of radial bins for R(r) (at most 100000)")
    # bounded below: the area of a bin of a subnormal radius underflows to 0 and R(r) came out NaN
    parser.add_argument("--r-max", type=float_in(1e-6, 1e6, "outer radius of the radial bins in mm"), default=None,
                        help="outer radius of the radial bins, mm (1e-6..1e6)")
    est = parser.add_argument_group("estimator and stop (docs/physics.md section 6)")
    est.add_argument("--target-on", choices=("Rd", "R_r"), default=None,
                     help="what --target-error bounds: Rd (default), or R_r: the median relative standard error "
                          "over R(r)'s bins, from the spread of the photon batches (needs --radial-bins)")
    est.add_argument("--roulette", type=roulette_pair, default=None, metavar="THRESHOLD,CHANCE",
                     help="Russian roulette in every layer below this weight, surviving with this chance (each in "
                          "(0, 1]); mcml: MCML's 1e-4,0.1 [labrig's: per layer, the weight a packet keeps over 15 "
                          "transport mean free paths, clipped to 1e-4..0.2, chance 0.2]")
    est.add_argument("--exit-scoring", choices=("expected", "all-or-none"), default=None,
                     help="at a surface to the ambient medium: expected (default): score the transmitted part "
                          "of the weight and go on with the reflected part; all-or-none: MCML's, one draw")
    est.add_argument("--mcml-estimator", action="store_true",
                     help="MCML's estimator: --roulette mcml --exit-scoring all-or-none (same expectation, more "
                          "interactions per photon; to compare with MCML)")
    parser.add_argument("--threads", type=int, default=None, help="threads (default: all cores)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--scheduler", nargs="?", const="local", default=None, metavar="ADDRESS",
                        help="run the photon batches on Dask workers: alone, an embedded cluster (one worker per "
                             "core); or a scheduler's address tcp://HOST:8786 (labrig[distributed]; the same "
                             "result as without)")


def run(args: argparse.Namespace) -> int:
    """Run the simulation described by ``args`` and print the result; returns the exit code (0)."""
    from labrig.sim.montecarlo import Layer, simulate

    if getattr(args, "_import_error", None):
        raise ConfigError(f"labrig sim mc cannot run: {args._import_error}. Install labrig[sim].", source="sim mc")
    if args.radial_bins and args.r_max is None:
        raise ConfigError("--radial-bins needs --r-max (outer radius in mm).", source="--r-max")
    if args.r_max is not None and not args.radial_bins:
        raise ConfigError("--r-max needs --radial-bins N (number of bins).", source="--radial-bins")
    target_on = getattr(args, "target_on", None)
    if target_on is not None and args.target_error is None:
        raise ConfigError(f"--target-on {target_on} says what --target-error bounds; give --target-error too "
                          "(with --photons the budget is fixed)", source="--target-on")
    if target_on == "R_r" and not args.radial_bins:
        raise ConfigError("--target-on R_r needs R(r)'s bins: add --radial-bins N --r-max MM", source="--target-on")
    roulette, exit_scoring = getattr(args, "roulette", None), getattr(args, "exit_scoring", None)
    if getattr(args, "mcml_estimator", False):
        if roulette is not None or exit_scoring is not None:
            raise ConfigError("--mcml-estimator sets --roulette mcml and --exit-scoring all-or-none; give either it "
                              "or those two", source="--mcml-estimator")
        roulette, exit_scoring = "mcml", "all-or-none"
    if roulette == "mcml":
        from labrig.sim.montecarlo import MCML_ROULETTE

        roulette = MCML_ROULETTE
    estimator = {"roulette": roulette, "exit_scoring": exit_scoring or "expected", "target_on": target_on or "Rd"}
    thickness = math.inf if args.thickness is None else args.thickness
    try:
        layer = Layer(mua=args.mua, mus=args.mus, g=args.g, n=args.n, thickness=thickness)
        if getattr(args, "scheduler", None) is not None:
            from labrig.batch import connect
            from labrig.sim.mc_dask import simulate as simulate_on

            with connect(args.scheduler) as cl:
                res = simulate_on(cl.client, [layer], photons=args.photons, target_error=args.target_error,
                                  max_photons=args.max_photons, seed=args.seed, radial_bins=args.radial_bins,
                                  r_max=args.r_max, **estimator)
        else:
            res = simulate([layer], n_above=1.0, n_below=1.0, photons=args.photons, target_error=args.target_error,
                           max_photons=args.max_photons, seed=args.seed, radial_bins=args.radial_bins,
                           r_max=args.r_max, threads=args.threads, **estimator)
    except ConfigError as err:  # name the command-line option rather than the API argument
        src = (err.source or "").replace("_", "-").split("/")[0].lstrip("-")
        raise ConfigError(str(err).split(": ", 1)[-1], source=f"--{src}" if src else None) from None
    out = res.to_json_dict()
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(f"Rd  = {res.Rd:.6f} +- {res.Rd_se:.6f}   (specular Rsp = {res.Rsp:.6f} excluded)")
        print(f"Tt  = {res.Tt:.6f} +- {res.Tt_se:.6f}   (unscattered {res.Tu:.6f} included)")
        print(f"A   = {res.A:.6f}")
        print(f"{res.photons} photons in {res.seconds:.2f} s" + ("" if res.converged else " (target not reached)"))
        if res.R_r.size:
            print("r_mm      R_r (1/mm^2)   se")
            for r, v, e in zip(res.r_mid, res.R_r, res.R_r_se, strict=True):
                print(f"{r:8.4f}  {v:12.6g}  {e:10.3g}")
    sys.stdout.flush()
    return 0
