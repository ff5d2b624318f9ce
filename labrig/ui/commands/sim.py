"""``labrig sim ...``: the simulated rig's own tools.

- ``labrig sim serve elliptec|obis``: serve a simulated device on a pseudo-terminal (first stdout line: its path).
- ``labrig sim mc ...``: Monte Carlo photon transport (MCML-style), JSON out.
- ``labrig sim phantoms -o DIR``: the paper's numerical-phantom experiment against Monte Carlo transport.
"""

from __future__ import annotations

import argparse
import importlib


def _deferred(module: str, attr: str):  # returns the loaded function
    def call(args: argparse.Namespace) -> int:
        return int(getattr(importlib.import_module(module), attr)(args) or 0)

    return call


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulated devices and Monte Carlo light transport")
    simsub = p.add_subparsers(dest="sim_command", metavar="SIMCOMMAND")
    serve = simsub.add_parser("serve", help="serve a simulated serial device on a pty (prints its path first)")
    mc = simsub.add_parser("mc", help="Monte Carlo photon transport in a slab or semi-infinite medium")
    ph = simsub.add_parser("phantoms", help="the paper's numerical-phantom experiment by Monte Carlo, with a report")
    for parser, module in ((serve, "labrig.sim.serve"), (mc, "labrig.sim.mc_cli"), (ph, "labrig.ui.phantoms_report")):
        try:
            importlib.import_module(module).add_arguments(parser)
        except ImportError as err:  # a missing optional dependency: say so when the command is used
            parser.set_defaults(_import_error=str(err))
        parser.set_defaults(func=_deferred(module, "run"))
    p.set_defaults(func=lambda a: p.print_help() or 2)
