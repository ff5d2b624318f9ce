"""Benchmark: the translucency change on a 12-megapixel image, against its bare FFTs and a straightforward version.

Question: how close is the full component-aware translucency change to the cost of the FFTs it cannot avoid,
how much faster is it than a straightforward implementation at equal or smaller error, and how much memory
does it take next to the image itself?

Scene: skin rendered with the component model (melanin unblurred, hemoglobin and shading blurred per channel
by the Jensen et al. 2001 Skin1 dipole, n = 1.4) at 0.05 mm/pixel, then relative noise ``--noise`` (0.5 %: the
simulated rig's sensor, 20 000 e- full well, at half scale averaged over 4 frames) multiplied in; the truth is
the same latent skin rendered with the target PSF (all lengths x K), noise-free. Every method is told the
noise (``noise=``) and gets the same pigment maps and the same regularization (the power-law signal model and
noise floor that labrig fits). ``--noise 0`` gives the noise-free scene, where the padding is the kernel's
0.999-energy radius (the pads the issue's first figures were measured with).

- labrig: ``change_translucency`` (float32, rfft2 with ``FFT_WORKERS`` threads). Per channel the
  deconvolution by the source PSF and the convolution with the target's are one transfer function (the kernel
  of ``kernels.wiener_kernel``: ``H_t / H_s`` for a blur, ``(H_t H_s + lambda) / (H_s^2 + lambda)`` where it
  sharpens), so each map takes one forward FFT and one inverse per channel; the shading's one forward FFT serves
  its three channel kernels. Reflection padding only as wide as the kernel's tail reaches above the map's noise
  (``kernels.pad_radius_px``: the edge error it leaves is under half the noise's standard deviation); kernel
  grids cut to their band (values under u/N dropped, no subnormals; a noisy map's kernel also beyond the
  frequency past which it would add under 0.02 of the noise's sd, kernels._noise_band); the result formed as
  ``max(diffuse, floor) * T[h]/h * T[s]/s`` in planes (no density log/exp pass), its elementwise work in
  cache-sized blocks on the same number of threads as the FFTs; kernels cached.
  "warm" reuses the kernels, "cold" runs after ``clear_cache`` (kernel design and radii), "the process's first
  change" is cold and also the process's first FFTs of these sizes. "mask = the whole frame": a skin mask
  that covers every pixel (the skin fills the frame), which must cost what no mask costs.
- bare FFTs of the unpadded image: the reference of every ratio column: the 4 forward rfft2 and 6 inverse
  irfft2 the change must do (shading 1 + 3, hemoglobin 3 + 3) as plain ``scipy.fft`` calls on float32
  planes of the image's own shape, inputs made outside the timing. "bare FFTs of labrig frames": the same on
  the padded frames labrig transformed (the same planning code). They are the floor of this method, not of
  every method: a pruned FFT that skips the band-limited spectra's zero columns would do less (labrig does
  not).
- straightforward: per component and channel, a Wiener deconvolution with full-size complex float64 FFTs
  (no padding; frequency and source-transfer grids made once per channel and frame shape) and then
  ``scipy.signal.fftconvolve(..., mode="same")`` with the target's pixel kernel (``psf_models`` ``kernel``,
  energy 0.999); "+ the same reflection padding" pads each map by labrig's radii, for equal error.

Times are the best of ``--reps`` alternated runs of every timed row, in an order that rotates (the machine may
be shared; the load average before and after is printed); the CPU column is this process's CPU time (all threads). Memory: the
peak resident set of a cold change above what the process held before it (the kernel's high-water mark, reset
through ``/proc/self/clear_refs``; pocketfft's scratch included), against :data:`RSS_TARGET`, next to the
peak of numpy's traced allocations.

Measured figures: docs/benchmarks.md.

Run: ``python bench/translucency.py`` (``--size 1000x750`` for a quick run).
"""

from __future__ import annotations

import argparse
import functools
import gc
import math
import os
import time
import tracemalloc
import types
from collections.abc import Callable

import numpy as np
import scipy.fft as sfft
from scipy import signal

from labrig.analysis import deconvolution as D
from labrig.analysis import psf_models
from labrig.analysis import translucency as T

PIXEL_MM = 0.05
SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"


def powerlaw(shape, beta, rng):
    fy = sfft.fftfreq(shape[0])
    fx = sfft.rfftfreq(shape[1])
    f = np.hypot(fy[:, None], fx[None, :])
    f[0, 0] = 1.0
    amp = f ** (-beta / 2)
    amp[0, 0] = 0.0
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    x = sfft.irfft2(spec, s=shape, workers=D.FFT_WORKERS)
    x -= x.mean()
    x /= x.std()
    return x


def render(maps, psf, p, B):
    c_m, c_h, c_s = maps
    tr = psf.transfers()
    s, _ = D.change_psf(np.exp(-c_s), [None] * 3, list(tr), p, noise=0.0, energy=0.9999)
    out = np.empty(c_m.shape + (3,), dtype=np.float32)
    for k in range(3):
        h, _ = D.change_psf(np.exp(-c_h * B[k, 1]), [None], [tr[k]], p, noise=0.0, energy=0.9999)
        out[..., k] = np.exp(-c_m * B[k, 0]) * h[0] * s[k]
    return out


def straightforward(dif, sep, src, tgt, p, filters, pad=None):
    """Per channel: Wiener deconvolution with full-size fft2 (float64), then fftconvolve with the target kernel.

    ``pad``: optional reflection padding per component and channel ({name: [r_R, r_G, r_B]}, pixels), the same
    radii labrig uses, so that its edges are as good (the fair comparison at equal error)."""
    B = np.asarray(sep.B)
    s_lin = np.exp(-sep.shading)
    model = psf_models.get_model(src.model, **dict(src.settings))
    out = np.empty(dif.shape)
    for k in range(3):
        ker = model.kernel(p, np.array(tgt.theta[k]), energy=0.999)
        grids: dict = {}  # this channel's frequency and source-transfer grids, once per frame shape
        parts = []
        for name, x in (("shading", s_lin), ("hemoglobin", np.exp(-B[k, 1] * sep.hemoglobin))):
            r = 0 if pad is None else pad[name][k]
            xp = np.pad(x, r, mode="symmetric") if r else x
            hw = xp.shape
            if hw not in grids:
                grids[hw] = (np.hypot(sfft.fftfreq(hw[0], d=p)[:, None], sfft.fftfreq(hw[1], d=p)[None, :]),
                             psf_models.transfer_grid(model, np.array(src.theta[k]), hw, p, rfft=False))
            f, hs = grids[hw]
            info = filters[name][k]
            lam = D._lambda(info.signal, info.noise, f)
            X = sfft.fft2(xp, workers=D.FFT_WORKERS)
            dec = sfft.ifft2(X * hs / (hs * hs + lam), workers=D.FFT_WORKERS).real
            conv = signal.fftconvolve(dec, ker, mode="same")
            parts.append(conv[r:r + x.shape[0], r:r + x.shape[1]] if r else conv)
        del grids
        mel = np.exp(-(sep.melanin * B[k, 0]))
        out[..., k] = mel * parts[0] * parts[1]
    return out


def fft_inputs(frame_s, frames_h):
    """Float32 planes of the frames' shapes, each with its transform ("rfft" or "dct"), made once, outside every
    timing."""
    return ((frame_s[0], np.random.default_rng(0).random(frame_s[1], dtype=np.float32)),
            [(kind, np.random.default_rng(1).random(sh, dtype=np.float32)) for kind, sh in frames_h])


def _forward(kind, a):
    if kind == "dct":
        return sfft.dctn(a, type=2, workers=D.FFT_WORKERS)
    return sfft.rfft2(a, workers=D.FFT_WORKERS)


def _inverse(kind, spec, shape):
    if kind == "dct":
        return sfft.idctn(spec, type=2, workers=D.FFT_WORKERS)
    return sfft.irfft2(spec, s=shape, workers=D.FFT_WORKERS)


def bare_ffts(inputs):
    """The transforms the change cannot avoid: the shading plane's 1 forward and 3 inverse (one per channel
    kernel) on its frame, and per channel 1 forward + 1 inverse of that channel's hemoglobin plane on its frame
    (float32, the same workers and scipy.fft calls; no kernel multiply, no copies)."""
    (kind, a), hs = inputs
    A = _forward(kind, a)
    for _ in range(3):
        _inverse(kind, A, a.shape)
    del A
    for kind_b, b in hs:
        _inverse(kind_b, _forward(kind_b, b), b.shape)


def timed(fn):
    """(wall seconds, CPU seconds of this process) of one call."""
    gc.collect()
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def rel_rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)) / np.mean(np.abs(b)))


def _status_kib(field: str) -> int | None:
    """A field of /proc/self/status in KiB (Linux), or None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def peak_rss(fn) -> tuple[float, float] | None:
    """(resident MiB before, peak resident MiB during) one call: the kernel's high-water mark VmHWM, reset
    first through /proc/self/clear_refs ("5", Linux >= 4.0), so every page the call touched counts, pocketfft's
    scratch and the threads' stacks included. None where the reset is unavailable."""
    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return None
    before = _status_kib("VmRSS")
    fn()
    hwm = _status_kib("VmHWM")
    if before is None or hwm is None:
        return None
    return before / 1024, hwm / 1024


#: Peak resident memory a cold change may add to what the process holds before it, in units of the image
#: (float32 RGB): its outputs (the result and the changed hemoglobin and shading components, 3 x) plus at most
#: one image's worth of what it keeps or needs meanwhile: the kernel grids it designs and caches (6 maps, each
#: a band of the map's DCT grid) and one map-sized spectrum with its channel buffer. With padded rfft2 frames
#: (``--no-dct``) the spectrum and buffers grow with the frame: RSS_TARGET_PADDED. The bench fails if a run
#: exceeds its target.
RSS_TARGET = 4.0
RSS_TARGET_PADDED = 5.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="4000x3000", help="WxH [4000x3000 = 12 MP]")
    ap.add_argument("--scale", type=float, default=1.5, help="target = source lengths x K [1.5]")
    ap.add_argument("--noise", type=float, default=0.005,
                    help="relative noise of the diffuse image, added to it and given to the change [0.005]")
    ap.add_argument("--skip-straightforward", action="store_true")
    ap.add_argument("--no-dct", action="store_true", help="padded rfft2 frames only (labrig's fallback)")
    ap.add_argument("--reps", type=int, default=5, help="repetitions of the timed rows [5]")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    p = PIXEL_MM
    B = T.B_DEFAULT
    rng = np.random.default_rng(0)
    src = T.parse_psf_spec(SKIN1)
    tgt = src.scaled(args.scale)
    sigma = float(args.noise)
    D.DCT_FRAMES = not args.no_dct
    load0 = os.getloadavg()

    t0 = time.perf_counter()
    maps = (0.5 + 0.15 * powerlaw((h, w), 3.0, rng), 0.4 + 0.1 * powerlaw((h, w), 3.0, rng),
            0.2 + 0.1 * powerlaw((h, w), 3.5, rng))
    dif = render(maps, src, p, B)
    truth = render(maps, tgt, p, B)
    del maps
    if sigma > 0:  # multiplicative (relative) noise, as the density's noise sigma is the diffuse's relative one
        dif *= (1.0 + sigma * np.random.default_rng(5).standard_normal(dif.shape)).astype(np.float32)
    gc.collect()
    t_scene = time.perf_counter() - t0
    image_bytes = dif.nbytes
    sep = T.separate_with_basis(dif)
    sep32 = T.Components(*(m.astype(np.float32) for m in (sep.melanin, sep.hemoglobin, sep.shading)), sep.B)
    full_mask = np.ones((h, w), bool)  # the skin fills the frame

    def change(mask=None):
        return T.change_translucency(dif, None, sep32, src, tgt, p, noise=sigma, mask=mask)

    def cold():
        D.clear_cache()
        change()

    t_first, c_first = timed(cold)  # the process's first change: kernel design and first FFTs of these sizes
    res = change()
    err = rel_rms(res.diffuse, truth)
    r_s = res.filters["shading"][0].radius_px
    r_h = [f.radius_px for f in res.filters["hemoglobin"]]
    masked = change(full_mask).diffuse
    masked_diff = float(np.max(np.abs(masked - res.diffuse)))
    del masked

    # The frames labrig transformed (same planning code as PSFChange): a DCT-II of the window where it has a
    # fast length, else the padded rfft2 frame.
    def frame_of(r):
        win = D._dct_window((h, w), (0, h, 0, w), r) if D.DCT_FRAMES else None
        if win is not None:
            return ("dct", (win[1] - win[0], win[3] - win[2]))
        return ("rfft", D._frame(np.zeros((h, w), np.float32), (0, h, 0, w), r)[2])

    frame_s = frame_of(r_s)
    frames_h = [frame_of(r) for r in r_h]
    inputs = fft_inputs(frame_s, frames_h)
    img_inputs = fft_inputs(("rfft", (h, w)), [("rfft", (h, w))] * 3)
    # The machine may be shared: alternate every timed row and keep each one's best of `reps` (wall and CPU).
    rows: dict[str, list[tuple[float, float]]] = {k: [] for k in ("bare", "img", "warm", "masked", "cold")}
    # The order rotates from one repetition to the next, so that no row always follows the same one.
    runs: list[tuple[str, Callable[[], object]]] = [
        ("img", functools.partial(bare_ffts, img_inputs)), ("bare", functools.partial(bare_ffts, inputs)),
        ("warm", change), ("masked", functools.partial(change, full_mask)), ("cold", cold)]
    for i in range(args.reps):
        for name, fn in runs[i % len(runs):] + runs[:i % len(runs)]:
            rows[name].append(timed(fn))
    best = {k: tuple(min(v) for v in zip(*rows[k], strict=True)) for k in rows}
    t_bare, c_bare = best["bare"]
    t_img, c_img = best["img"]
    t_warm, c_warm = best["warm"]
    t_mask, c_mask = best["masked"]
    t_cold, c_cold = best["cold"]
    del inputs, img_inputs
    # The FFTs inside one warm run, timed where they happen (CPU seconds; the same calls, same arrays).
    inner = {"cpu": 0.0, "n": 0}
    real = D.sfft

    def counted(fn):
        def call(*a, **k):
            c = time.process_time()
            out = fn(*a, **k)
            inner["cpu"] += time.process_time() - c
            inner["n"] += 1
            return out
        return call

    D.sfft = types.SimpleNamespace(rfft2=counted(real.rfft2), irfft2=counted(real.irfft2),
                                   dctn=counted(real.dctn), idctn=counted(real.idctn),
                                   next_fast_len=real.next_fast_len, fftfreq=real.fftfreq,
                                   rfftfreq=real.rfftfreq, fftshift=real.fftshift)
    try:
        _, c_inner_total = timed(change)
    finally:
        D.sfft = real

    d64 = dif.astype(np.float64)
    t_64, c_64 = timed(lambda d=d64: T.change_translucency(d, None, sep, src, tgt, p, noise=sigma))
    res64 = T.change_translucency(d64, None, sep, src, tgt, p, noise=sigma)
    err64 = rel_rms(res64.diffuse, truth)
    f32_vs_64 = rel_rms(res.diffuse, res64.diffuse)
    filters = res64.filters
    del res64, d64, res
    gc.collect()

    # Peak memory of one cold run: resident (every page touched, pocketfft's scratch included) and traced
    # (numpy's allocations only; tracemalloc does not see pocketfft's C++ buffers).
    D.clear_cache()  # outside the measurement: the old kernels' pages must not be counted as the run's
    rss = peak_rss(change)
    D.clear_cache()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    change()
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()

    if not args.skip_straightforward:
        t_sf, c_sf = timed(lambda: straightforward(dif, sep, src, tgt, p, filters))
        sf = straightforward(dif, sep, src, tgt, p, filters)
        err_sf = rel_rms(sf, truth)
        pads = {"shading": [r_s] * 3, "hemoglobin": r_h}
        t_sfp, c_sfp = timed(lambda: straightforward(dif, sep, src, tgt, p, filters, pads))
        sf = straightforward(dif, sep, src, tgt, p, filters, pads)
        err_sfp = rel_rms(sf, truth)
        del sf
    plain = T.change_translucency(dif, None, None, src, tgt, p, noise=sigma).diffuse
    err_plain = rel_rms(plain, truth)
    del plain
    err_none = rel_rms(dif, truth)
    load1 = os.getloadavg()

    mp = w * h / 1e6
    print(f"translucency change, {w}x{h} ({mp:.1f} MP) x 3, Skin1 dipole -> lengths x {args.scale}, "
          f"{p} mm/px, relative noise {sigma:g}, scene {t_scene:.1f} s")
    print(f"padding radius: shading {r_s} px, hemoglobin {r_h} px; frames {frame_s}, {frames_h}; "
          f"fft workers {D.FFT_WORKERS}; best of {args.reps} alternated runs; load average (1 min) "
          f"{load0[0]:.1f} before, {load1[0]:.1f} after, on {os.cpu_count()} CPUs")
    print()
    print(f"{'method':<46} {'wall s':>8} {'ratio':>7} {'cpu s':>8} {'ratio':>7} {'rel rms err':>12}")

    def row(name, t, c, e="-"):
        e = e if isinstance(e, str) else f"{e:.2e}"
        print(f"{name:<46} {t:8.2f} {t / t_img:7.2f} {c:8.2f} {c / c_img:7.2f} {e:>12}")

    row("bare FFTs of the unpadded image (reference)", t_img, c_img)
    row("bare FFTs of labrig frames (4 forward + 6 inverse)", t_bare, c_bare)
    row("labrig float32, warm (kernels cached)", t_warm, c_warm, err)
    row("labrig float32, warm, mask = the whole frame", t_mask, c_mask, err)
    row("labrig float32, cold (kernel design)", t_cold, c_cold, err)
    row("labrig float32, the process's first change", t_first, c_first, err)
    row("labrig float64", t_64, c_64, err64)
    if not args.skip_straightforward:
        row("straightforward (fft2 Wiener + fftconvolve)", t_sf, c_sf, err_sf)
        row("straightforward + the same reflection padding", t_sfp, c_sfp, err_sfp)
    print(f"{'plain per-channel method (labrig)':<46} {'':>8} {'':>7} {'':>8} {'':>7} {err_plain:12.2e}")
    print(f"{'no change (input vs truth)':<46} {'':>8} {'':>7} {'':>8} {'':>7} {err_none:12.2e}")
    print()
    print(f"change / bare FFTs of the unpadded image: warm {t_warm / t_img:.2f}x wall (target <= 1.5), cold "
          f"{t_cold / t_img:.2f}x wall (target <= 1.8); of labrig's frames: warm {t_warm / t_bare:.2f}x, cold "
          f"{t_cold / t_bare:.2f}x; padded frames / unpadded FFTs {t_bare / t_img:.2f}x")
    print(f"masked (whole frame) / unmasked warm: {t_mask / t_warm:.3f}x wall (target <= 1.10); results differ "
          f"by at most {masked_diff:.1e}")
    print(f"full change / its own {inner['n']} FFT calls timed inside the run: {c_inner_total:.2f} s / "
          f"{inner['cpu']:.2f} s cpu = {c_inner_total / inner['cpu']:.2f}x")
    if not args.skip_straightforward:
        print(f"straightforward / labrig: warm {t_sf / t_warm:.2f}x wall, {c_sf / c_warm:.2f}x cpu; cold "
              f"{t_sf / t_cold:.2f}x wall (target >= 3); error {err:.2e} vs {err_sf:.2e}")
        print(f"straightforward at equal error (same padding) / labrig: warm {t_sfp / t_warm:.2f}x wall, "
              f"{c_sfp / c_warm:.2f}x cpu; cold {t_sfp / t_cold:.2f}x wall; error {err:.2e} vs {err_sfp:.2e}")
    print(f"float32 vs float64 result: {f32_vs_64:.2e} relative rms")
    print(f"peak traced memory of a cold run (numpy only): {peak / 2**20:.0f} MiB = {peak / image_bytes:.2f} x "
          f"the image ({image_bytes / 2**20:.0f} MiB float32)")
    rss_target = RSS_TARGET if D.DCT_FRAMES else RSS_TARGET_PADDED
    if rss is None:
        print("peak resident memory: not measurable here (no /proc/self/clear_refs)")
    else:
        add = rss[1] - rss[0]
        print(f"peak resident memory of a cold run (pocketfft's scratch included): {rss[1]:.0f} MiB, "
              f"{add:.0f} MiB above the {rss[0]:.0f} MiB held before = {add * 2**20 / image_bytes:.2f} x the "
              f"image (target <= {rss_target:g} x)")
    if not math.isfinite(err):
        raise SystemExit("non-finite error")
    if rss is not None and (rss[1] - rss[0]) * 2**20 > rss_target * image_bytes:
        raise SystemExit(f"peak resident memory above the target of {rss_target:g} x the image")


if __name__ == "__main__":
    main()
