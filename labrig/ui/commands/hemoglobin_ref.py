"""``labrig hemoglobin-reference SESSION.h5``: the hemoglobin direction from a pressure-blanching session.

The session is one the ``hemoglobin-reference`` protocol recorded (``labrig run hemoglobin-reference``): a PP/PS
pair of a skin site before pressure, one while a glass slide blanches it (a ``pressed_pair`` step), and one of the
white reference through the same slide (its own density, subtracted). The direction is the difference of the two
skin captures' mean densities over a region (``labrig.analysis.hemoglobin_reference``; docs/hemoglobin_reference.md).

It prints the direction, its uncertainty, its handle on the app's plane and its angle to the published default
(and, for a simulated session, to the simulated skin's true vector), and with ``-o`` writes a basis file that
``labrig translucency --basis FILE`` reads: ``{"melanin": [R, G, B], "hemoglobin": [R, G, B]}`` plus the
measurement under ``"hemoglobin_reference"`` (which that reader ignores).
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from labrig.argtypes import parse_region
from labrig.errors import ConfigError, InputError

#: The key of the basis file under which the measurement is written (the basis reader ignores it).
RECORD_KEY = "hemoglobin_reference"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hemoglobin-reference", help="the hemoglobin direction from a pressure-blanching session",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", metavar="SESSION.h5", help="a session of the hemoglobin-reference protocol")
    p.add_argument("--region", metavar="R0,R1,C0,C1",
                   help="rows R0..R1 and columns C0..C1 (end exclusive) of the 2x2-binned image over which the means "
                        "are taken, the same for both captures: the pressed skin [the whole frame]")
    p.add_argument("--before", metavar="CAPTURE", help="the capture before pressure [the pair step before the "
                   "pressed one, of the same sample]")
    p.add_argument("--blanched", metavar="CAPTURE", help="the capture under pressure [the pressed_pair step's, on skin]")
    p.add_argument("--glass", metavar="CAPTURE|none|OD",
                   help="the slide's own density: a capture of the white reference through it, none, or a density "
                        "(one number, or R,G,B) [the pressed_pair step's on the white reference]")
    p.add_argument("--melanin", choices=("ica", "default"), default="ica",
                   help="the melanin vector of the basis file: ICA's on the capture before pressure (when it is "
                        "physical), or the published default [ica]")
    p.add_argument("-o", "--output", metavar="BASIS.json", help="write the basis file (labrig translucency --basis)")
    p.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=run)


def _glass_value(text: str) -> list[float] | None:
    """A --glass density (one number or R,G,B), or None when the text is not numbers."""
    import math

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        return None
    if len(vals) not in (1, 3) or not all(math.isfinite(v) and 0 <= v < 3 for v in vals):
        raise ConfigError(f"--glass {text}: a density is one number or R,G,B, each within 0..3 (a clear slide: about "
                          "0.08)", source="--glass")
    return vals * (3 // len(vals))


def _step_types(session: Any) -> tuple[dict[str, str], set[str]]:
    """The session protocol's step ids -> step type names, and the samples its white steps name. A protocol text
    that cannot be read gives the step ids the shipped hemoglobin-reference protocol uses."""
    from labrig.errors import LabrigError
    from labrig.protocols import parse_protocol

    whites = {"white"}
    try:
        spec = parse_protocol(session.protocol_text, "the session's protocol")
    except LabrigError:
        return {"before": "pair", "blanched": "pressed_pair", "glass": "pressed_pair"}, whites
    whites |= {str(s.step.sample) for s in spec.steps if s.step.type_name == "white"}  # type: ignore[attr-defined]
    return {s.id: s.step.type_name for s in spec.steps}, whites


def unpressed_pairs(session: Any, sample: str | None = None) -> tuple[list[Any], list[Any]]:
    """The session's PP/PS pairs (of ``sample``) that show the sample as it is, and those left out: the pairs of
    ``pressed_pair`` steps, taken under a glass slide (pressure blanching), are another state of the skin, and
    averaging one with the unpressed pairs makes an image of neither."""
    types, _ = _step_types(session)
    pairs = session.captures(kind="pair", sample=sample)
    pressed = [c for c in pairs if types.get(c.step) == "pressed_pair"]
    return [c for c in pairs if c not in pressed], pressed


def find_captures(session: Any) -> dict[str, Any]:
    """The session's before, blanched and glass pairs, as the hemoglobin-reference protocol names them: the
    blanched capture is a ``pressed_pair`` step's on a sample other than the white reference, the glass one a
    ``pressed_pair`` step's on the white reference's sample, the before one the latest ``pair`` step's capture of
    the blanched sample taken before it. A protocol text that cannot be read falls back on the step ids the
    shipped protocol gives (before, blanched, glass). Values are captures or None."""
    pairs = session.captures(kind="pair")
    types, whites = _step_types(session)
    pressed = [c for c in pairs if types.get(c.step) == "pressed_pair"]
    blanched = next((c for c in reversed(pressed) if c.sample not in whites), None)
    glass = next((c for c in reversed(pressed) if c.sample in whites), None)
    before = None
    if blanched is not None:
        before = next((c for c in reversed(pairs) if c.seq < blanched.seq and c.sample == blanched.sample
                       and types.get(c.step) == "pair"), None)
    return {"before": before, "blanched": blanched, "glass": glass}


def _named(session: Any, name: str, option: str) -> Any:
    for c in session.captures(kind="pair"):
        if c.name == name:
            return c
    held = ", ".join(c.name for c in session.captures(kind="pair")) or "none"
    raise ConfigError(f"{option} {name}: the session holds no PP/PS pair of that name (its pairs: {held})",
                      source=option)


def _truth(session: Any) -> Any:
    """The simulated skin's true hemoglobin vector, or None for a real session."""
    if not session.sim_config:
        return None
    from labrig.sim.config import WorldConfig

    cfg = WorldConfig.from_toml(session.sim_config)
    skins = [s for s in cfg.samples if s.kind == "skin" and s.skin is not None]
    chosen = next((s for s in skins if s.id == "skin"), skins[0] if skins else None)
    return None if chosen is None or chosen.skin is None else chosen.skin.b_hemoglobin


def measure(path: str, *, region: str | None = None, before: str | None = None, blanched: str | None = None,
            glass: str | None = None, melanin: str = "ica") -> dict[str, Any]:
    """Everything the command prints and writes: ``result`` (a HemoglobinReference), ``melanin`` (3,),
    ``melanin_source``, ``captures`` (names), ``region``, ``truth`` (or None) and ``record`` (the JSON record)."""
    import numpy as np

    from labrig.analysis.basis import DEFAULT_HEMOGLOBIN, DEFAULT_MELANIN
    from labrig.analysis.hemoglobin_reference import hemoglobin_reference, region_density
    from labrig.errors import ArchiveError
    from labrig.pipeline import pair_images
    from labrig.session import open_session

    with open_session(path, "r") as session:
        found = find_captures(session)
        if before:
            found["before"] = _named(session, before, "--before")
        if blanched:
            found["blanched"] = _named(session, blanched, "--blanched")
        glass_od = None
        if glass is not None:
            if glass == "none":
                found["glass"] = None
            elif (glass_od := _glass_value(glass)) is None:
                found["glass"] = _named(session, glass, "--glass")
            else:
                found["glass"] = None
        if found["blanched"] is None:
            raise ArchiveError("the session holds no blanched capture (a pressed_pair step's PP/PS pair of the skin "
                               "under a glass slide): record one with `labrig run hemoglobin-reference`, or name it "
                               "with --blanched CAPTURE", path=path)
        if found["before"] is None:
            raise ArchiveError(f"the session holds no PP/PS pair of {found['blanched'].sample} taken before the blanched "
                               f"capture {found['blanched'].name}: name it with --before CAPTURE", path=path)
        if not session.captures(kind="white"):
            raise ArchiveError("the session holds no white reference (kind 'white') to normalize by", path=path)
        imgs = {k: pair_images(session, c) for k, c in found.items() if c is not None}
        truth = _truth(session)
        centred = pair_images(session, found["before"], centre=True) if melanin == "ica" else None
    shape = imgs["before"].diffuse.shape
    reg = parse_region(region, shape, "binned image", masks=False)  # a box: the mean of the pressed area
    if imgs["blanched"].diffuse.shape != shape:
        raise InputError("the before and blanched captures differ in size; they must come from one camera",
                         name="blanched")
    dens = {k: region_density(im.diffuse, valid=im.valid, region=reg if k != "glass" else None,
                              name=found[k].name) for k, im in imgs.items()}
    g: Any = dens.get("glass") if glass_od is None else np.asarray(glass_od)
    result = hemoglobin_reference(dens["before"], dens["blanched"], glass=g)
    bm, m_source = np.asarray(DEFAULT_MELANIN), "the published default"
    if centred is not None:
        from labrig.analysis.skin import skin_map
        from labrig.retouch import centred_basis

        _choice, est = centred_basis(centred, skin_map(imgs["before"].diffuse).weight)
        if est is not None and bool(np.all(est.B[:, 0] >= 0)):
            bm, m_source = est.B[:, 0] / np.linalg.norm(est.B[:, 0]), f"ICA on {found['before'].name} (physical)"
        else:
            m_source = "the published default (ICA on the capture before pressure gave no physical melanin vector)"
    names = {k: (None if c is None else c.name) for k, c in found.items()}
    record = {"source": "hemoglobin-reference", "session": os.path.abspath(path), "captures": names,
              "region": None if reg is None else list(reg),
              "glass": names["glass"] if glass_od is None else glass_od,
              "melanin_source": m_source, **result.as_dict()}
    if truth is not None:
        record["angle_to_truth_deg"] = result.angle_to(truth)
    return {"result": result, "melanin": np.asarray(bm, dtype=np.float64), "melanin_source": m_source,
            "captures": names, "region": reg, "truth": truth, "record": record,
            "default_angle": result.angle_to(DEFAULT_HEMOGLOBIN)}


def basis_file(melanin: Any, record: dict[str, Any]) -> dict[str, Any]:
    """The basis file's content: the format ``labrig translucency --basis FILE`` reads (and the app writes), unit
    vectors, with the measurement under :data:`RECORD_KEY`."""
    import numpy as np

    bm = np.asarray(melanin, dtype=np.float64)
    return {"melanin": [float(v) for v in bm / np.linalg.norm(bm)],
            "hemoglobin": [float(v) for v in record["hemoglobin"]], RECORD_KEY: record}


def run(args: argparse.Namespace) -> int:
    from labrig.outputs import check_outputs

    if args.output:
        check_outputs([(args.output, "--output")], [args.session], overwrite=args.overwrite)
    got = measure(args.session, region=args.region, before=args.before, blanched=args.blanched, glass=args.glass,
                  melanin=args.melanin)
    r, caps = got["result"], got["captures"]
    b = r.hemoglobin
    print(f"session {args.session}: before {caps['before']}, blanched {caps['blanched']}, glass "
          f"{caps['glass'] or (args.glass if args.glass not in (None, 'none') else 'none')}; region "
          f"{'whole frame' if got['region'] is None else ','.join(map(str, got['region']))}")
    print(f"difference of mean densities {r.difference[0]:.4f} {r.difference[1]:.4f} {r.difference[2]:.4f} (glass "
          f"subtracted), signal-to-noise {r.snr:.1f}")
    print(f"hemoglobin direction b_H = ({b[0]:.4f}, {b[1]:.4f}, {b[2]:.4f}) +- {r.sigma_deg:.2f} deg (rms); handle "
          f"(p1, p2) = ({r.handle[0]:.4f}, {r.handle[1]:.4f}), in-plane angle {r.plane_angle_deg:.2f} +- "
          f"{r.plane_sigma_deg:.2f} deg")
    print(f"angle to the published default b_H: {got['default_angle']:.2f} deg")
    if got["truth"] is not None:
        print(f"angle to the simulated skin's true b_H: {r.angle_to(got['truth']):.2f} deg (in the plane "
              f"{r.plane_angle_to(got['truth']):.2f} deg)")
    for w in r.warnings:
        print(f"warning: {w}")
    if args.output:
        with open(args.output, "w", encoding="utf-8") as fh:
            json.dump(basis_file(got["melanin"], got["record"]), fh, indent=1)
        print(f"wrote {args.output} (melanin: {got['melanin_source']}); use it with labrig translucency --basis "
              f"{args.output}")
    return 0
