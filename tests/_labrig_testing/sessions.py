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


def pair_session(path: Path, diffuse: Any, specular: Any, white_rgb: Any, eps: float = 0.002,
                 pixel_mm: float = 0.05) -> None:
    """A session holding one white reference and one PP/PS pair rendered from known components (RGGB raw,
    ``pixel_mm`` after 2x2 binning): the translucency and app tests' session input."""
    from labrig.analysis.bayer import expand
    from labrig.session import create_session

    black, t = 100.0, 0.01

    def raw(rate_rgb):  # counts = black + rate * t, on the sensor grid (2x2 tiles share one RGB value)
        return np.rint(black + expand(rate_rgb, "RGGB") * t).astype(np.uint16)

    def analyzer(d, s, theta_deg):  # I = D/2 + S[(1 - eps) cos^2 + eps] (labrig's convention)
        c2 = np.cos(np.radians(theta_deg)) ** 2
        return d / 2 + s * ((1 - eps) * c2 + eps)

    s = create_session(path, protocol="test", protocol_text="", operator="t", rig_toml="", steps=["w", "p"])
    s.add_sample("white", "reference")
    s.add_sample("skin", "subject")
    def pf(n):
        return {"exposure_s": [t] * n, "gain": [1.0] * n, "black_level": [black] * n,
                "white_level": [65535.0] * n, "timestamp": [0.0] * n, "polarizer_deg": [0.0] * n}

    s.begin_step("w")
    wd = np.broadcast_to(white_rgb, diffuse.shape)
    s.add_capture("white", np.stack([raw(analyzer(wd, 0 * wd, 0)), raw(analyzer(wd, 0 * wd, 90))]), pf(2),
                  sample="white", step="w", attrs={"bayer": "RGGB", "pixel_mm": pixel_mm / 2,
                                                   "analyzer": ["parallel", "crossed"]})
    s.finish_step("w")
    s.begin_step("p")
    s.add_capture("pair", np.stack([raw(analyzer(diffuse, specular, 0)), raw(analyzer(diffuse, specular, 90))]),
                  pf(2), sample="skin", step="p", attrs={"bayer": "RGGB", "pixel_mm": pixel_mm / 2})
    s.finish_step("p")
    s.set_calibration("polarizer", {"extinction": eps})
    s.close()
