"""Session summaries and small simulated worlds for the protocol tests."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from labrig.sim.config import WorldConfig

#: The smallest sensor with which the shipped sim protocols complete: the shipped field of view at a quarter
#: of the pixels (160 x 120 is too few for the polarizer calibration's Malus fit on the phantom: its
#: parallel-angle uncertainty exceeds the 2 degree limit and the step refuses the sample).
SMALL_SENSOR = (320, 240)


def session_digest(session: Any) -> list[tuple[str, ...]]:
    """Capture-for-capture summary of a session that does not depend on sequence numbers or timestamps.

    Captures that name other captures (a pair's dark, say) refer to them by position, since sequence
    numbers differ after a resume (the archive keeps the superseded captures of an interrupted attempt);
    timestamps differ because the mount starts from home after a resume, so moves take other times.
    """
    out: list[tuple[str, ...]] = []
    caps = session.captures()
    index = {c.name: f"#{i}" for i, c in enumerate(caps)}

    def ref(x: Any) -> Any:
        return index.get(x, x) if isinstance(x, str) else x

    for c in caps:
        pf = {k: [ref(x) for x in np.asarray(v).tolist()] for k, v in sorted(c.per_frame.items())
              if k != "timestamp"}
        attrs = sorted((k, [ref(x) for x in v] if isinstance(v, list) else ref(v)) for k, v in c.attrs.items())
        out.append((c.kind, str(c.sample), c.step, hashlib.sha256(c.frames.tobytes()).hexdigest(), str(pf),
                    str(attrs)))
    return out


def write_small_world(folder: Path, name: str = "small-world.toml") -> Path:
    """The default world with a :data:`SMALL_SENSOR` sensor, as a world TOML in ``folder``."""
    wc = WorldConfig()
    wc = wc.replace(sensor=dataclasses.replace(wc.sensor, width=SMALL_SENSOR[0], height=SMALL_SENSOR[1]))
    path = folder / name
    path.write_text(wc.to_toml(), encoding="utf-8")
    return path
