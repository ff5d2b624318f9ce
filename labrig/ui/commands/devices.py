"""``labrig devices --rig RIG``: open every device, print its identity and state, close it."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("devices", help="open every device of a rig, print identity and state, close")
    p.add_argument("--rig", default="sim", help="a shipped rig name (sim) or a rig TOML path [sim]")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from labrig.rig import load_rig, opened_rig

    config = load_rig(args.rig)
    out = {}
    with opened_rig(config) as rig:
        for name, dev in rig.devices.items():
            ident = asdict(dev.identity())
            state = dev.state()
            out[name] = {"kind": config.devices[name].kind, "identity": ident, "state": state}
    if args.json:
        print(json.dumps(out, indent=2, default=str))
        return 0
    print(f"rig: {config.name} ({config.source}){' [simulated]' if config.simulated else ''}")
    for name, info in out.items():
        i = info["identity"]
        print(f"  {name:<12} {info['kind']:<8} {i['model']} s/n {i['serial']} fw {i['firmware']}  @ {i['port']}")
        for k, v in info["state"].items():
            print(f"  {'':<12} {'':<8}   {k} = {v}")
    return 0
