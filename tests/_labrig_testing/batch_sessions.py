"""Small PSF sessions for the batch tests (tests/batch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: fit options small enough for a test (a few tenths of a second per fit), the same in batch and serial
FIT = {"model": "dipole", "settings": {"n": 1.4, "beam_waist_mm": 0.0}, "seed": 3, "nwalkers": 16,
       "max_steps": 600}


def make_psf_session(path: Path, seed: int, *, mua: float = 0.05, musp: float = 1.5, size: int = 64,
                     flat: bool = False) -> Path:
    """A session with one bracketed PSF capture (RGGB, 12 bit, G channel) of a dipole spot and its darks, as
    tests/psf/test_fit_checks.py makes them, smaller; ``flat``: and a flat capture (20 % corner vignetting)."""
    from labrig.analysis.bayer import channel_map
    from labrig.analysis.psf_models import get_model
    from labrig.session import create_session

    rng = np.random.default_rng(seed)
    h = w = size
    p_mm, black, white, k_e = 0.06, 64.0, 4095.0, 5.0
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    rr = np.hypot(xx - h / 2 + 0.2, yy - w / 2 - 0.3) * p_mm
    gains = np.array([1.0, 0.7, 0.4])[channel_map("RGGB", (h, w))]
    dipole = get_model("dipole", n=1.4)
    lit = 3e8 * dipole.profile(rr.ravel(), (mua, musp)).reshape(h, w) * p_mm**2 * gains
    exposures = [1e-3, 1e-2, 1e-1]
    s = create_session(path, protocol="psf-spot", protocol_text="", operator="test", rig_toml="", steps=["psf"],
                       durable=False)
    with s:
        s.add_sample("P1", "phantom")
        s.begin_step("psf")
        darks, frames = [], []
        for t in exposures:
            dark = black + rng.normal(0, 2.5 / k_e, (1, h, w))
            darks.append(s.add_capture("dark", np.clip(np.rint(dark), 0, white).astype(np.uint16),
                                       {"exposure_s": [t], "gain": [1.0], "black_level": [black],
                                        "white_level": [white], "timestamp": [0.0]}, sample=None, step="psf"))
            e = lit * t * k_e
            frames.append(np.clip(np.rint((e + rng.normal(0, 1, e.shape) * np.sqrt(e + 2.5**2)) / k_e + black),
                                  0, white).astype(np.uint16))
        n = len(exposures)
        s.add_capture("psf", np.stack(frames), {"exposure_s": exposures, "gain": [1.0] * n,
                                                "black_level": [black] * n, "white_level": [white] * n,
                                                "timestamp": [0.0] * n, "dark": darks},
                      sample="P1", step="psf", attrs={"bayer": "RGGB", "pixel_mm": p_mm, "channels": ["G", "R"]})
        if flat:
            vig = 1.0 - 0.2 * (rr / rr.max()) ** 2
            fl = black + 2000.0 * gains * vig + rng.normal(0, 2.0, (4, h, w))
            s.add_capture("flat", np.clip(np.rint(fl), 0, white).astype(np.uint16),
                          {"exposure_s": [0.01] * 4, "gain": [1.0] * 4, "black_level": [black] * 4,
                           "white_level": [white] * 4, "timestamp": [0.0] * 4}, sample=None, step="psf",
                          attrs={"bayer": "RGGB"})
        s.set_calibration("camera", {"e_per_count": k_e, "read_noise_e": 2.5})
        s.finish_step("psf")
    return path


def make_rig_psf_session(path: Path, seed: int) -> Path:
    """A session as ``labrig run psf-spot --rig sim`` makes it, the world's seed ``seed``: the simulated rig's
    camera (640 x 480 RGGB, 0.05 mm pixels), phantom_0.5, one capture per laser line (red, green, blue: one lit
    channel each) with its exposure bracket to the noise floor and a dark per exposure. What a user's PSF
    session holds, against :func:`make_psf_session`'s 64 x 64 spot."""
    import dataclasses

    from labrig.protocols import load_protocol, run_protocol
    from labrig.rig import load_rig

    rig = load_rig("sim")
    rig = dataclasses.replace(rig, simulation={**(rig.simulation or {}), "seed": int(seed)})
    session = run_protocol(load_protocol("psf-spot"), rig, path, operator_name="bench", progress=False,
                           handle_sigint=False)
    session.close()
    return path
