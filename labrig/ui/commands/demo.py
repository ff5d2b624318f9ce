"""``labrig demo``: the whole method on the simulated rig, with a report (the README's main job)."""

from __future__ import annotations

import argparse

from labrig.argtypes import int_in


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run everything on the simulated rig and write a session and an HTML report")
    p.add_argument("--rig", default="sim", help="rig to run on [sim]")
    p.add_argument("-o", "--output", default="demo-out", help="output folder (must not hold a session) [demo-out]")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1, "seed of the fits and the separation"), default=0,
                   help="seed of the fits and the separation, 0..2**32-1 [0]")
    p.add_argument("--no-mc", action="store_true", help="skip the Monte Carlo numerical phantoms")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--replace", action="store_true",
                   help="replace the session and report of an earlier demo in the output folder (nothing else)")
    p.add_argument("--skip-disk-check", action="store_true",
                   help="start even when the free disk space looks too small for the demo's frames")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import shutil
    from pathlib import Path

    from labrig.errors import ConfigError
    from labrig.ui.demo import run_demo

    out = Path(args.output)
    # before anything is written: the output, the rig and the demo protocol against it
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out} is a file, not a folder: give a folder for the session and the report",
                          source="-o")
    if (out / "session.h5").exists() and not args.replace:
        raise ConfigError(f"{out / 'session.h5'} exists: choose an empty output folder, or pass --replace to "
                          "replace an earlier demo's session and report", source="-o")
    from labrig.protocols import check_against_rig, dry_run, load_protocol
    from labrig.rig import frame_size, load_rig
    from labrig.ui.commands._disk import check_free_space

    spec, rig_config = load_protocol("demo"), load_rig(args.rig)
    check_against_rig(spec, rig_config)
    if not args.skip_disk_check:
        check_free_space(out / "session.h5", dry_run(spec)[1], frame_size(rig_config), command="run the demo")
    if args.replace and (out / "session.h5").exists():
        from labrig.session import open_session

        with open_session(out / "session.h5") as s:
            if s.protocol != "demo":
                raise ConfigError(f"{out / 'session.h5'} is a {s.protocol!r} session, not a demo: refusing to "
                                  "replace it; choose another -o", source="--replace")
        (out / "session.h5").unlink()
        shutil.rmtree(out / "session.h5.wal", ignore_errors=True)
        shutil.rmtree(out / "report", ignore_errors=True)

    res = run_demo(args.output, rig=args.rig, seed=args.seed, progress=not args.no_progress, mc=not args.no_mc)
    print(f"session: {res.session_path}")
    for c in res.validation:
        print(f"  {c.target:<14} error (noise-corrected) method {c.corrected_method:.3f}  "
              f"best plain blur {c.corrected_blur:.3f}  unprocessed {c.corrected_source:.3f}")
    print(f"report:  {res.report_path}")
    from labrig.ui.demo import timing_table

    print("where the time went:\n" + timing_table(res.timings, res.background))
    return 0
