"""How fast does the simulated camera render a 2048 x 1536 frame, and what do its shortcuts cost in accuracy?

Run: ``python bench/render.py`` (``--size 1024x768`` for a quicker run, ``--repeat N``).

Each row times one step of the renderer and, where a shortcut is taken, the simple baseline it replaces,
measured in the same run, with the error of the shortcut against that baseline:

* cold frame (a new World: empty cache; best of ``--repeat`` new worlds) vs the plain float64 evaluation of
  the same frame (``render.reference_scene``: normals over the whole frame, transfer on the whole DCT grid,
  full transforms, specular lobe everywhere; then the same sensor step). Error: largest deviation of the
  photon rate from the reference, relative to the reference's local mean (15 x 15 pixels);
* first frame after a sample change (the world has rendered another sample: its geometry, sensor and, for
  phantoms, the shading spectrum are cached) and cached frame, both vs the cold frame;
* PP/PS pair from the cache;
* PSF spot frame (lamp off, one laser line), windowed spot vs the spot evaluated over the whole frame
  (error: largest per-pixel difference in electrons, in units of the read noise);
* subsurface blur: the renderer's band-limited DCT (frequencies where |H| > ``render.TRANSFER_FLOOR``) vs the
  full DCT, and the full DCT convolution vs padded FFT convolution with the model's pixel kernel
  (scipy.signal.fftconvolve, symmetric padding by the kernel radius), errors relative to the mean;
* shot noise: hybrid Poisson/normal draw vs exact Poisson for every pixel (error: relative difference of
  the measured variance / mean of a flat field, which is 1 for both).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import numpy as np
import scipy.signal
from scipy.ndimage import uniform_filter

from labrig.analysis.psf_models import get_model
from labrig.sim import render
from labrig.sim import sensor as sim_sensor
from labrig.sim.config import OpticsConfig, SensorConfig, WorldConfig
from labrig.sim.render import Scene, blur, dct_transfer, render_frame
from labrig.sim.world import World

OFFSET = 12.3


class Timing(float):
    """Wall seconds of the best run; ``cpu`` holds that run's process CPU seconds (all threads)."""

    cpu: float = math.nan


def timed(fn, repeat: int = 1):
    """Best wall time of ``repeat`` runs (a :class:`Timing`), and the result of the last run."""
    best = Timing(math.inf)
    out = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = time.perf_counter() - t0
        if wall < best:
            best = Timing(wall)
            best.cpu = time.process_time() - c0
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="2048x1536", help="WIDTHxHEIGHT (default 2048x1536)")
    ap.add_argument("--repeat", type=int, default=5,
                    help="repetitions of every timed step, each cold one on a new world (best is shown)")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    cfg = WorldConfig(sensor=SensorConfig(width=width, height=height), optics=OpticsConfig(pixel_mm=0.015))
    rows: list[tuple[str, float, str, float | None, str]] = []

    # -- cold vs reference, sample change, cached -----------------------------------------------------------
    warm = World(cfg)  # first frame of the process: imports, FFT plans, model set-up
    warm.set_sample("white")
    t_first, _ = timed(lambda: render_frame(warm, 0.01, 1.0))
    rows.append(("first frame in the process (white)", t_first, "", None, "one-time set-up"))
    for sid, before in (("phantom_0.5", "phantom_0.2"), ("skin", "phantom_0.5")):
        def cold_world(sid: str = sid) -> World:
            cw = World(cfg)
            cw.set_sample(sid)
            cw.set_rotator("analyzer", OFFSET)
            return cw

        worlds = [cold_world() for _ in range(args.repeat)]
        t_cold, (f_cold, _) = timed(lambda worlds=worlds: render_frame(worlds.pop(), 0.01, 1.0, frame_index=0),
                                    args.repeat)
        w = cold_world()
        rate, info = render.photon_rate(w, 0.01, 1.0)

        def reference_frame(sid: str = sid, info: dict = info) -> tuple[np.ndarray, np.ndarray]:
            rw = cold_world()
            d, s = render.reference_scene(rw, sid)
            ref = d / 2 + (s * info["analyzer_transmission"] if info["specular"] else 0.0)
            return ref, Scene.sensor(rw).expose(ref.astype(np.float32), 0.01, 1.0, rng=render.frame_rng(0, 0))

        t_ref, (ref, _) = timed(reference_frame, args.repeat)
        dev = float(np.max(np.abs(rate - ref) / uniform_filter(ref, 15, mode="nearest")))
        rows.append((f"{sid} frame, cold (empty cache)", t_cold, "plain float64 evaluation", t_ref,
                     f"max dev {dev:.1e} of local mean"))
        def changed_world(sid: str = sid, before: str = before) -> World:
            sw = World(cfg)
            sw.set_sample(before)
            render_frame(sw, 0.01, 1.0)
            sw.set_sample(sid)
            sw.set_rotator("analyzer", OFFSET)
            return sw

        changed = [changed_world() for _ in range(args.repeat)]
        t_change, _ = timed(lambda changed=changed: render_frame(changed.pop(), 0.01, 1.0, frame_index=0),
                            args.repeat)
        rows.append((f"{sid} frame, first after {before}", t_change, "cold (empty cache)", t_cold, ""))
        t_hot, (f_hot, _) = timed(lambda w=w: render_frame(w, 0.01, 1.0, frame_index=0), args.repeat)
        same = "bit-identical" if np.array_equal(f_cold, f_hot) else "DIFFERENT"
        rows.append((f"{sid} frame, cached", t_hot, "cold (empty cache)", t_cold, same))

    w = World(cfg)
    w.set_sample("phantom_0.2")
    w.set_rotator("analyzer", OFFSET)
    render_frame(w, 0.01, 1.0)

    def pair() -> None:
        w.set_rotator("analyzer", OFFSET)
        render_frame(w, 0.01, 1.0)
        w.set_rotator("analyzer", OFFSET + 90)
        render_frame(w, 0.01, 1.0)

    t_pair, _ = timed(pair, args.repeat)
    rows.append(("PP/PS pair, cached", t_pair, "", None, ""))

    # -- PSF spot: window vs whole frame --------------------------------------------------------------------
    t_exp = 2e-3
    for power in (0.5, 0.005):
        def spot_world(c: WorldConfig, power: float = power) -> World:
            sw = World(c)
            sw.set_sample("phantom_0.5")
            sw.set_illumination(False)
            sw.set_rotator("analyzer", OFFSET + 90)
            sw.set_laser("red", on=True, power_mw=power, spot_mm=(1.0, -0.5))
            return sw

        fresh = [spot_world(cfg) for _ in range(args.repeat)]
        t_spot_cold, _ = timed(lambda fresh=fresh: render_frame(fresh.pop(), t_exp, 1.0), args.repeat)
        w = spot_world(cfg)
        render_frame(w, t_exp, 1.0)
        t_spot, _ = timed(lambda w=w: render_frame(w, t_exp, 1.0), args.repeat)
        rate_win, info = render.photon_rate(w, t_exp, 1.0)
        wf = spot_world(dataclasses.replace(cfg, render=dataclasses.replace(cfg.render, skip_floor_sigma=0.0)))
        render.photon_rate(wf, t_exp, 1.0)  # fill the profile table cache
        t_full, (rate_full, _) = timed(lambda wf=wf: render.photon_rate(wf, t_exp, 1.0), args.repeat)
        t_win, _ = timed(lambda w=w: render.photon_rate(w, t_exp, 1.0), args.repeat)
        resp = Scene.sensor(w).response
        err_e = float(np.max(np.abs(rate_full - rate_win) * resp * t_exp)) / cfg.sensor.read_noise_e
        win = info["lasers"]["red"]["window_px"]
        frac = (win[1] - win[0]) * (win[3] - win[2]) / (width * height)
        rows.append((f"PSF spot frame {power} mW, cached (window {frac:.0%})", t_spot, "cold", t_spot_cold, ""))
        rows.append((f"  spot photon rate {power} mW, windowed", t_win, "whole frame", t_full,
                     f"max diff {err_e:.1e} read-noise sigma"))

    # -- subsurface blur: band-limited DCT vs full DCT vs padded FFT -----------------------------------------
    sample = cfg.sample("phantom_0.5")
    model = get_model("dipole", n=sample.n)
    th = sample.theta()[1]
    p = cfg.optics.pixel_mm
    bw = World(cfg)
    img = render._geometry(bw, sample).cos_i
    hd = dct_transfer(model, th, img.shape, p)
    t_dct, out_dct = timed(lambda: blur(img, hd), args.repeat)
    hb = render._sample_transfer(bw, sample)[1]

    def band_limited() -> np.ndarray:
        spec = render._dct_lowpass(img, hb.shape)
        spec *= hb
        return render._idct_lowpass(spec, img.shape)

    t_bl, out_bl = timed(band_limited, args.repeat)
    err = float(np.max(np.abs(out_bl - out_dct)) / img.mean())
    rows.append((f"subsurface blur, band-limited DCT ({hb.shape[0]} x {hb.shape[1]})", t_bl, "full DCT",
                 t_dct, f"max diff {err:.1e} of mean"))
    kern = model.kernel(p, th, energy=0.999)
    half = kern.shape[0] // 2

    def padded() -> np.ndarray:
        return scipy.signal.fftconvolve(np.pad(img, half, mode="symmetric"), kern.astype(np.float32),
                                        mode="valid")

    t_fft, out_fft = timed(padded, args.repeat)
    err = float(np.max(np.abs(out_dct - out_fft)) / img.mean())
    rows.append((f"subsurface blur (full DCT), kernel {kern.shape[0]} px", t_dct,
                 "padded FFT with pixel kernel", t_fft, f"max diff {err:.1e} of mean"))

    # -- shot noise: hybrid vs exact Poisson ----------------------------------------------------------------
    sensor = Scene.sensor(World(dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, vignetting=0.0))))
    flat = sensor.flat((2e6, 2e6, 2e6))
    rng = np.random.default_rng(0)
    t_hyb, f_hyb = timed(lambda: sensor.expose(flat, 0.005, 1.0, rng=rng), args.repeat)
    mu = sensor.mean_electrons(flat, 0.005)
    threshold = sim_sensor.GAUSSIAN_ABOVE_E
    sim_sensor.GAUSSIAN_ABOVE_E = math.inf  # baseline: exact Poisson for every pixel
    try:
        t_poi, f_poi = timed(lambda: sensor.expose(flat, 0.005, 1.0, rng=rng), args.repeat)
    finally:
        sim_sensor.GAUSSIAN_ABOVE_E = threshold
    g = sensor.channels == 1
    k = sensor.system_gain(1.0)

    def excess(frame: np.ndarray) -> float:  # measured shot variance / mean - 1 (0 for Poisson)
        var = np.var(frame[g].astype(float)) * k * k - cfg.sensor.read_noise_e**2 - k * k / 12
        return var / float(mu[g].mean()) - 1

    rows.append((f"sensor step (shot noise normal above {threshold:g} e-)", t_hyb, "exact Poisson everywhere",
                 t_poi, f"var/mean-1: {excess(f_hyb):+.4f} vs {excess(f_poi):+.4f}"))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"labrig sim render benchmark, {width} x {height}, pixel {p} mm (best of {args.repeat}); "
          f"{os.cpu_count()} CPUs, load average {load:.1f} at the end (wall times grow with the load)")
    print("times: wall s (process CPU s, both FFT threads)")
    print(f"{'step':56s} {'time':>14s}  {'baseline':28s} {'time':>14s} {'speed-up':>8s}  error")

    def fmt(t: float | None) -> str:
        if t is None:
            return " " * 14
        return f"{t:6.3f} ({getattr(t, 'cpu', math.nan):5.3f})"

    for name, t, base, tb, note in rows:
        ratio = f"{tb / t:7.1f}x" if tb is not None else " " * 8
        print(f"{name:56s} {fmt(t)}  {base:28s} {fmt(tb)} {ratio}  {note}")


if __name__ == "__main__":
    main()
