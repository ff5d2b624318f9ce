"""``labrig run PROTOCOL --rig RIG -o SESSION.h5`` and ``labrig resume SESSION.h5``."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a capture protocol (a shipped name or a TOML path) into a session")
    p.add_argument("protocol", help="shipped protocol name or path to a protocol TOML file")
    p.add_argument("--rig", default="sim", help="shipped rig name or rig TOML path [sim]")
    p.add_argument("-o", "--output", help="session file to create (HDF5)")
    p.add_argument("--operator", help="operator name recorded in the session [login name]")
    p.add_argument("--dry-run", action="store_true", help="print the steps, frame count and duration; move nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--allow-skips", action="store_true",
                   help="exit 0 even when a step was skipped (e.g. for laser safety); the summary lists them")
    p.add_argument("--skip-disk-check", action="store_true",
                   help="start even when the free disk space looks too small for the planned frames")
    p.set_defaults(func=run)
    r = sub.add_parser("resume", help="continue an interrupted session at its first unfinished step")
    r.add_argument("session", help="session file (HDF5)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--allow-skips", action="store_true", help="exit 0 even when a step was skipped")
    r.add_argument("--skip-disk-check", action="store_true",
                   help="continue even when the free disk space looks too small for the frames left")
    r.set_defaults(func=resume)

#: exit code of a run that completed with skipped steps (without --allow-skips)
EXIT_SKIPPED = 3


def _summary(path: str, session: object, allow_skips: bool) -> int:
    """Print the session's outcome and the steps it skipped, with why; the exit code."""
    status = session.status  # type: ignore[attr-defined]
    n = len(session.captures())  # type: ignore[attr-defined]
    skipped = [r for r in session.steps if r.status == "skipped"]  # type: ignore[attr-defined]
    session.close()  # type: ignore[attr-defined]
    print(f"session {path}: {status}, {n} captures" + (f", {len(skipped)} step(s) skipped" if skipped else ""))
    for r in skipped:
        print(f"  skipped {r.id}: {r.reason}")
    if status != "complete":
        print(f"  continue it with `labrig resume {path}`")
        return 1
    if skipped and not allow_skips:
        print(f"  (exit {EXIT_SKIPPED}: steps were skipped; pass --allow-skips to accept that)")
        return EXIT_SKIPPED
    return 0


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from labrig.errors import ConfigError
    from labrig.protocols import check_against_rig, check_simulated_devices, dry_run, load_protocol, run_protocol
    from labrig.rig import frame_size, load_rig
    from labrig.ui.commands._disk import check_free_space

    spec = load_protocol(args.protocol)
    rig_config = load_rig(args.rig)
    check_against_rig(spec, rig_config)  # laser lines and powers, before the dry run too
    if args.dry_run:
        if rig_config.simulated:  # opening a simulated rig moves nothing: check what its devices report too
            check_simulated_devices(spec, rig_config)
        lines, frames, seconds = dry_run(spec)
        print(f"protocol {spec.name} ({spec.source}), {len(spec.steps)} steps, session kind {spec.session_kind}")
        print("\n".join(lines))
        print(f"total: at most {frames} frames, about {seconds:.0f} s")
        return 0
    if not args.output:
        raise ConfigError("give the session file to write with -o SESSION.h5", source="-o")
    if Path(args.output).exists():
        raise ConfigError(f"{args.output} exists; choose a new file, or continue it with `labrig resume "
                          f"{args.output}`", source="-o")
    if not args.skip_disk_check:  # before the rig opens: nothing has moved yet
        check_free_space(args.output, dry_run(spec)[1], frame_size(rig_config), command="run")
    session = run_protocol(spec, rig_config, args.output, operator_name=args.operator,
                           progress=not args.no_progress)
    return _summary(args.output, session, args.allow_skips)


def _check_resume_space(path: str) -> None:
    """The free-disk check for the frames a resume can still take: the dry run's total less those kept."""
    from labrig.errors import LabrigError
    from labrig.protocols import dry_run, parse_protocol
    from labrig.rig import frame_size, parse_rig
    from labrig.session import open_session
    from labrig.ui.commands._disk import check_free_space

    try:
        with open_session(path) as s:
            if s.status == "complete":
                return
            spec = parse_protocol(s.protocol_text, f"{path}:/session/protocol")
            caps = s.captures()
            kept = sum(c.n_frames for c in caps)
            if caps:  # as stored: (H, W) or (H, W, 3), counted as W x (H times the colours)
                shape = caps[-1].frame_shape
                size: tuple[int, int] | None = (int(shape[1]), int(shape[0]) * (int(shape[2]) if len(shape) > 2 else 1))
            else:
                size = frame_size(parse_rig(s.rig_toml, f"{path}:/session/rig", stored=True))
    except LabrigError:
        return  # a damaged or unreadable session: resume says what is wrong, with the fix
    check_free_space(path, max(dry_run(spec)[1] - kept, 0), size, command="resume")


def resume(args: argparse.Namespace) -> int:
    from labrig.protocols import resume_protocol

    if not args.skip_disk_check:
        _check_resume_space(args.session)
    session = resume_protocol(args.session, progress=not args.no_progress)
    return _summary(args.session, session, args.allow_skips)
