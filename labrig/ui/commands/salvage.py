"""``labrig salvage SESSION.h5``: fold what is intact in a damaged side folder into the session file."""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "salvage", help="recover a session whose side journal (SESSION.h5.wal/) is damaged, cut or missing",
        description="Recover every intact capture and analysis of an interrupted session from its parts (each "
                    "carries its own record), when the side journal can no longer be trusted. Steps whose end "
                    "the journal no longer shows are marked failed, so `labrig resume` takes them again; the "
                    "consolidated file is checked before it replaces the old one, and the side folder is set "
                    "aside (renamed), not deleted.")
    p.add_argument("session", help="the session file (SESSION.h5)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from labrig.session import salvage_session

    plan = salvage_session(args.session)
    print(f"{args.session}: salvaged ({plan.reason})")
    for name in plan.recovered:
        print(f"  recovered {name}")
    for sid in plan.uncertain_steps:
        print(f"  step {sid}: whether it finished is unknown; marked failed, `labrig resume` takes it again "
              "(its captures stay in the file, superseded)")
    for what in plan.unusable:
        print(f"  not recovered: {what}")
    if plan.lost_lines:
        print(f"  {plan.lost_lines} journal line(s) could not be read; what they recorded is lost")
    print(f"  laser energy on record: {plan.laser_mj:.4g} mJ (the larger of the last record and the archived "
          "laser frames)")
    print(f"  the damaged side folder is kept as {plan.kept}; delete it once you are satisfied")
    print(f"next: `labrig verify {args.session}`, then `labrig resume {args.session}` to finish the protocol")
    return 0
