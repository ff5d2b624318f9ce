"""Benchmark: the translucency change on a 12-megapixel image, against its bare FFTs and a straightforward version.

Question: how close is the full component-aware translucency change to the cost of the FFTs it cannot avoid,
how much faster is it than a straightforward implementation at equal or smaller error, and how much memory
does it take next to the image itself?

Scene: skin rendered with the component model (melanin unblurred, hemoglobin and shading blurred per channel
by the Jensen et al. 2001 Skin1 dipole, n = 1.4) at 0.05 mm/pixel, noise-free; the truth is the same latent skin
rendered with the target PSF (all lengths x K). Both methods get the same pigment maps and the same
regularization (the power-law signal model and noise floor that labrig fits).

- labrig: ``change_translucency`` (float32, rfft2 with ``FFT_WORKERS`` threads). Per channel the
  deconvolution by the source PSF and the convolution with the target's are one transfer function (the
  Wiener-Hunt kernel ``H_t H_s / (H_s^2 + lambda)``), so each map takes one forward FFT and one inverse per
  channel; the shading's one forward FFT serves its three channel kernels. Reflection padding by the
  kernel's support; kernel grids cut to their band (values under u/N dropped, no subnormals); the result
  formed as ``max(diffuse, floor) * T[h]/h * T[s]/s`` in planes (no density log/exp pass), its elementwise
  work in cache-sized blocks on the same number of threads as the FFTs; kernels cached.
  "cold" is the first call of the process after ``clear_cache`` (kernel design, and the process's first
  FFTs of these sizes); "warm" reuses the kernels.
- bare FFTs: the 4 forward rfft2 and 6 inverse irfft2 the change must do (shading 1 + 3, hemoglobin 3 + 3),
  as plain ``scipy.fft`` calls on float32 planes of the very frame shapes labrig transformed (the same
  planning code), inputs made outside the timing. It is the floor of this method, not of every method: a
  pruned FFT that skips the band-limited spectra's zero columns would do less (labrig does not).
- straightforward: per component and channel, a Wiener deconvolution with full-size complex float64 FFTs
  (no padding; frequency and source-transfer grids made once per channel and frame shape) and then
  ``scipy.signal.fftconvolve(..., mode="same")`` with the target's pixel kernel (``psf_models`` ``kernel``,
  energy 0.999); "+ the same reflection padding" pads each map by labrig's radii, for equal error.

Times are the best of ``--reps`` alternated runs (the machine may be shared); the CPU column is this
process's CPU time (all threads), the ratio columns divide by the bare FFTs' row.

Run: ``python bench/translucency.py`` (``--size 1000x750`` for a quick run).
"""

from __future__ import annotations

import argparse
import gc
import math
import resource
import time
import tracemalloc
import types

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


def fft_inputs(shape_s, shapes_h):
    """Float32 planes of the frames' shapes (made once, outside every timing)."""
    return (np.random.default_rng(0).random(shape_s, dtype=np.float32),
            [np.random.default_rng(1).random(sh, dtype=np.float32) for sh in shapes_h])


def bare_ffts(inputs):
    """The FFTs the change cannot avoid: the shading plane's 1 rfft2 and 3 irfft2 (one per channel kernel)
    on its padded frame, and per channel 1 rfft2 + 1 irfft2 of that channel's hemoglobin plane on its frame
    (float32, the same workers and scipy.fft calls; no kernel multiply, no copies)."""
    a, hs = inputs
    A = sfft.rfft2(a, workers=D.FFT_WORKERS)
    for _ in range(3):
        sfft.irfft2(A, s=a.shape, workers=D.FFT_WORKERS)
    del A
    for b in hs:
        sfft.irfft2(sfft.rfft2(b, workers=D.FFT_WORKERS), s=b.shape, workers=D.FFT_WORKERS)


def timed(fn):
    """(wall seconds, CPU seconds of this process) of one call."""
    gc.collect()
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def rel_rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)) / np.mean(np.abs(b)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="4000x3000", help="WxH [4000x3000 = 12 MP]")
    ap.add_argument("--scale", type=float, default=1.5, help="target = source lengths x K [1.5]")
    ap.add_argument("--skip-straightforward", action="store_true")
    ap.add_argument("--reps", type=int, default=7, help="repetitions of the warm and bare timings [7]")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    p = PIXEL_MM
    B = T.B_DEFAULT
    rng = np.random.default_rng(0)
    src = T.parse_psf_spec(SKIN1)
    tgt = src.scaled(args.scale)

    t0 = time.perf_counter()
    maps = (0.5 + 0.15 * powerlaw((h, w), 3.0, rng), 0.4 + 0.1 * powerlaw((h, w), 3.0, rng),
            0.2 + 0.1 * powerlaw((h, w), 3.5, rng))
    dif = render(maps, src, p, B)
    truth = render(maps, tgt, p, B)
    del maps
    gc.collect()
    t_scene = time.perf_counter() - t0
    image_bytes = dif.nbytes
    sep = T.separate_with_basis(dif)
    sep32 = T.Components(*(m.astype(np.float32) for m in (sep.melanin, sep.hemoglobin, sep.shading)), sep.B)

    D.clear_cache()
    t_cold, c_cold = timed(lambda: T.change_translucency(dif, None, sep32, src, tgt, p, noise=0.0))
    res = T.change_translucency(dif, None, sep32, src, tgt, p, noise=0.0)
    err = rel_rms(res.diffuse, truth)
    r_s = res.filters["shading"][0].radius_px
    r_h = [f.radius_px for f in res.filters["hemoglobin"]]

    # The frames labrig transformed (same planning code as change_psf).
    zero = np.zeros((h, w), np.float32)
    frame_s = D._frame(zero, (0, h, 0, w), r_s)[2]
    frames_h = [D._frame(zero, (0, h, 0, w), r)[2] for r in r_h]
    del zero
    inputs = fft_inputs(frame_s, frames_h)
    # The machine is shared: alternate the two measurements and keep the best of `reps` (wall and CPU).
    warm, bare = [], []
    for _ in range(args.reps):
        bare.append(timed(lambda x=inputs: bare_ffts(x)))
        warm.append(timed(lambda: T.change_translucency(dif, None, sep32, src, tgt, p, noise=0.0)))
    t_bare, c_bare = (min(v) for v in zip(*bare, strict=True))
    t_warm, c_warm = (min(v) for v in zip(*warm, strict=True))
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
                                   next_fast_len=real.next_fast_len, fftfreq=real.fftfreq,
                                   rfftfreq=real.rfftfreq, fftshift=real.fftshift)
    try:
        _, c_inner_total = timed(lambda: T.change_translucency(dif, None, sep32, src, tgt, p, noise=0.0))
    finally:
        D.sfft = real
    del inputs
    img_inputs = fft_inputs((h, w), [(h, w)] * 3)
    t_bare_img = min(timed(lambda x=img_inputs: bare_ffts(x))[0] for _ in range(args.reps))
    del img_inputs

    d64 = dif.astype(np.float64)
    t_64, c_64 = timed(lambda d=d64: T.change_translucency(d, None, sep, src, tgt, p, noise=0.0))
    res64 = T.change_translucency(d64, None, sep, src, tgt, p, noise=0.0)
    err64 = rel_rms(res64.diffuse, truth)
    f32_vs_64 = rel_rms(res.diffuse, res64.diffuse)
    filters = res64.filters
    del res64, d64
    gc.collect()

    # Peak memory of one cold run (numpy allocations; pocketfft's scratch is outside tracemalloc).
    D.clear_cache()
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    T.change_translucency(dif, None, sep32, src, tgt, p, noise=0.0)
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
    plain = T.change_translucency(dif, None, None, src, tgt, p, noise=0.0).diffuse
    err_plain = rel_rms(plain, truth)
    del plain
    err_none = rel_rms(dif, truth)

    mp = w * h / 1e6
    print(f"translucency change, {w}x{h} ({mp:.1f} MP) x 3, Skin1 dipole -> lengths x {args.scale}, "
          f"{p} mm/px, scene {t_scene:.1f} s")
    print(f"padding radius: shading {r_s} px, hemoglobin {r_h} px; frames {frame_s}, {frames_h}; "
          f"fft workers {D.FFT_WORKERS}; best of {args.reps} for bare and warm")
    print()
    print(f"{'method':<46} {'wall s':>8} {'ratio':>7} {'cpu s':>8} {'ratio':>7} {'rel rms err':>12}")

    def row(name, t, c, e="-"):
        e = e if isinstance(e, str) else f"{e:.2e}"
        print(f"{name:<46} {t:8.2f} {t / t_bare:7.2f} {c:8.2f} {c / c_bare:7.2f} {e:>12}")

    row("bare FFTs of labrig frames (4 rfft2 + 6 irfft2)", t_bare, c_bare)
    print(f"{'bare FFTs of the unpadded image (reference)':<46} {t_bare_img:8.2f} {t_bare_img / t_bare:7.2f}")
    row("labrig float32, warm (kernels cached)", t_warm, c_warm, err)
    row("labrig float32, cold (kernel design)", t_cold, c_cold, err)
    row("labrig float64", t_64, c_64, err64)
    if not args.skip_straightforward:
        row("straightforward (fft2 Wiener + fftconvolve)", t_sf, c_sf, err_sf)
        row("straightforward + the same reflection padding", t_sfp, c_sfp, err_sfp)
    print(f"{'plain per-channel method (labrig)':<46} {'':>8} {'':>7} {'':>8} {'':>7} {err_plain:12.2e}")
    print(f"{'no change (input vs truth)':<46} {'':>8} {'':>7} {'':>8} {'':>7} {err_none:12.2e}")
    print()
    print(f"full change / bare FFTs: warm {t_warm / t_bare:.2f}x wall, {c_warm / c_bare:.2f}x cpu; cold "
          f"{t_cold / t_bare:.2f}x wall (target <= 1.5)")
    print(f"full change / its own {inner['n']} FFT calls timed inside the run: {c_inner_total:.2f} s / "
          f"{inner['cpu']:.2f} s cpu = {c_inner_total / inner['cpu']:.2f}x")
    if not args.skip_straightforward:
        print(f"straightforward / labrig: warm {t_sf / t_warm:.2f}x wall, {c_sf / c_warm:.2f}x cpu; cold "
              f"{t_sf / t_cold:.2f}x wall (target >= 3); error {err:.2e} vs {err_sf:.2e}")
        print(f"straightforward at equal error (same padding) / labrig: warm {t_sfp / t_warm:.2f}x wall, "
              f"{c_sfp / c_warm:.2f}x cpu; cold {t_sfp / t_cold:.2f}x wall; error {err:.2e} vs {err_sfp:.2e}")
    print(f"float32 vs float64 result: {f32_vs_64:.2e} relative rms")
    print(f"peak traced memory of a cold run: {peak / 2**20:.0f} MiB = {peak / image_bytes:.2f} x the image "
          f"({image_bytes / 2**20:.0f} MiB float32); process max RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB")
    if not math.isfinite(err):
        raise SystemExit("non-finite error")


if __name__ == "__main__":
    main()
