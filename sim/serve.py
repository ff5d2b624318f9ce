"""``labrig sim serve elliptec|obis``: a simulated serial device on a pseudo-terminal.

The first line of standard output is the pty's path (flushed at once), so a script can read it and open the
device with any program (a vendor tool, another Python library, ``screen``). The device is served until
SIGINT or SIGTERM; the exit code is 0 then (1 when a configured fault disconnected the device).

Examples::

    labrig sim serve elliptec --bus 0:ELL14,1:ELL18 --realtime
    labrig sim serve obis --wavelength 520 --max-mw 50

``--realtime`` runs the simulated clock in real time (a 90 deg move takes as long as a real motor's);
without it moves complete at once. ``--world-config`` takes a world TOML (:class:`labrig.sim.config.WorldConfig`).
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from labrig.argtypes import float_in
from labrig.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``serve`` options to ``parser``."""
    parser.add_argument("device", choices=["elliptec", "obis"], help="which simulated device to serve")
    parser.add_argument("--bus", default="0:ELL14", help="Elliptec modules, ADDRESS:MODEL,... (0:ELL14)")
    parser.add_argument("--serial", default=None, help="serial number(s) (comma list for several modules)")
    parser.add_argument("--pulses", default=None, help="Elliptec pulses per 360 deg reported by 'in' (143360)")
    parser.add_argument("--line", default="red", help="OBIS laser line name in the world (red)")
    parser.add_argument("--wavelength", type=float_in(100, 3000, "OBIS wavelength in nm"), default=637.0,
                        help="OBIS wavelength, nm (637)")
    parser.add_argument("--max-mw", type=float_in(1e-6, 1e6, "OBIS maximum power in mW"), default=100.0,
                        help="OBIS maximum power, mW (100)")
    parser.add_argument("--faults", default=None, help="name of a registered fault plan")
    parser.add_argument("--world-config", default=None, type=Path, help="world configuration TOML file")
    parser.add_argument("--realtime", action="store_true", help="simulated time runs in real time")


def _world(args: argparse.Namespace) -> Any:
    from labrig.sim.clock import SimClock
    from labrig.sim.world import World, register_world

    config = None
    if args.world_config is not None:
        from labrig._toml import read_text
        from labrig.sim.config import WorldConfig

        text = read_text(args.world_config, "world configuration (--world-config)")
        try:
            config = WorldConfig.from_toml(text)
        except ConfigError as err:
            raise ConfigError(f"{err} (--world-config)", source=str(args.world_config)) from None
    return register_world("serve", World(config, clock=SimClock(instant=not args.realtime)))


def build_host(args: argparse.Namespace) -> Any:
    """The :class:`~labrig.sim._serial_host.SerialHost` the arguments describe."""
    from labrig.sim._serial_host import SerialHost
    from labrig.sim.faults import get_plan

    _world(args)
    query: dict[str, str] = {"world": "serve"}
    if args.device == "elliptec":
        from labrig.sim.elliptec import model_from_query

        query["bus"] = args.bus
        if args.serial:
            query["serial"] = args.serial
        if args.pulses:
            query["pulses"] = args.pulses
        model = model_from_query(query)
    else:
        from labrig.sim.obis import model_from_query as obis_model

        query.update(line=args.line, wavelength=str(args.wavelength), max_mw=str(args.max_mw))
        if args.serial:
            query["serial"] = args.serial
        model = obis_model(query)
    return SerialHost(model, faults=get_plan(args.faults), url=f"sim://{args.device}")


def run(args: argparse.Namespace) -> int:
    """Serve the device on a pty until SIGINT/SIGTERM; print the pty path first. Returns the exit code."""
    from labrig.sim._serial_host import PtyServer

    host = build_host(args)
    server = PtyServer(host)
    stop = {"flag": False}

    def on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(server.path, flush=True)
        print(f"serving a simulated {args.device} on {server.path} "
              f"({'real time' if args.realtime else 'instant clock'}); Ctrl-C to stop", file=sys.stderr,
              flush=True)
        why = server.serve(lambda: stop["flag"])
    finally:
        server.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0 if why == "stopped" else 1
