"""``labrig calibrate-camera SESSION.h5``: the camera's conversion gain and read noise from the session's own
repeated frames (EMVA 1288 photon transfer, :mod:`labrig.photon_transfer`)."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "calibrate-camera",
        help="the camera's conversion gain (e-/count) and read noise (e-) from a session's repeated frames",
        description="Measure the camera's noise calibration from a session's frames that were taken twice with "
                    "the same settings (the white reference's repeats, a pair's repeats, dark captures of two "
                    "frames): variance against mean above the dark, binned by level (EMVA 1288 Release 4.0, "
                    "sec. 6.3, the photon transfer method). Prints the result beside the calibration the session "
                    "recorded (the rig file's [devices.CAMERA.noise]); --record stores it as the session's "
                    "'camera' calibration with source 'photon transfer'.")
    p.add_argument("session", help="the session file (SESSION.h5)")
    p.add_argument("--record", action="store_true",
                   help="store the result as the session's 'camera' calibration (refused where it has one, "
                        "unless --replace)")
    p.add_argument("--replace", action="store_true", help="with --record: replace the session's calibration")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from labrig.errors import ArchiveError, ConfigError
    from labrig.photon_transfer import photon_transfer
    from labrig.pipeline import camera_noise
    from labrig.session import open_session

    if args.replace and not args.record:
        raise ConfigError("--replace only goes with --record", source="--replace")
    with open_session(args.session, "a" if args.record else "r") as session:
        res = photon_transfer(session)
        for line in res.describe():
            print(line)
        old = session.calibration("camera")
        recorded = None
        try:  # as the translucency tools read it
            recorded = camera_noise(session)
        except ArchiveError as err:  # (e_per_count <= 0, not finite): said; --record --replace replaces it
            why = str(err).removeprefix(f"{err.path}: ") if err.path else str(err)
            print(f"the session's camera calibration cannot be used ({why}); --record --replace replaces it")
        else:
            if recorded is not None:
                k, r, _words = recorded
                print(f"the session's camera calibration: {k:g} e-/count at unit gain, read noise {r:g} e- "
                      f"(source: {(old or {}).get('source', 'not recorded')}); measured / recorded: conversion "
                      f"gain {res.e_per_count / k:.3f}, read noise " + (f"{res.read_noise_e / r:.3f}" if r > 0 else "-"))
            elif old:  # (camera_noise reads none without both)
                print("the session's camera calibration lacks e_per_count or read_noise_e (it has "
                      f"{', '.join(sorted(old))}); --record --replace replaces it")
            else:
                print("the session has no camera calibration")
        if args.record:
            if old and not args.replace:
                src = old.get("source", "not recorded")
                raise ConfigError(f"{args.session} has a camera calibration (source: {src}); give --replace to "
                                  "replace it with the measured one", source="--record")
            session.set_calibration("camera", res.calibration())
            print(f"recorded as the session's camera calibration (source: photon transfer) in {args.session}")
    return 0

