"""Benchmark: write throughput of the session archive, as a ratio to numpy writing the same bytes.

Question: how fast does ``Session.add_capture`` archive raw frames, with and without compression, next to
``ndarray.tofile`` / ``np.save`` of the same bytes to the same folder, measured in the same run (target: a
ratio of at least 0.8)? And what does lossless compression save?

Frames: a 12-bit sensor-like scene, 1536 x 2048 uint16 (skin-like shading with texture, a saturated laser
spot and its halo, black level 64, Poisson shot noise at 2 e-/DN, read noise 2.5 DN, clipped at 4095), a
few hundred MB in all, archived in captures of ``--per-capture`` frames. Each configuration is timed
``--repeats`` times and the fastest run is kept, for the archive and the baselines alike.

Configurations: ``live -> file`` names the compression as each capture is committed and in SESSION.h5
after ``close()`` (the default is ``none -> gzip``: commit uncompressed, compress while consolidating).
An uncompressed capture is committed as one raw file (frames by ``tofile``, a JSON trailer) whose XXH3-128
frame digests are computed in a second thread during the write: on a quiet 2-core machine the hash is
hidden behind the write, on a loaded one it is not (compare the CPU columns, which the load hardly moves).
Columns: ``add_capture`` is the time the protocol waits for (every capture committed: written, renamed and
journaled); ``+close`` adds creating the session and the consolidation into the single SESSION.h5 at the end
(a copy of the capture files into it, compressing them where live and file differ). ``durable`` fsyncs each capture and its journal line (so a power cut cannot lose a committed
capture); its baseline is tofile followed by fsync. Ratios > 1 mean faster than numpy. ``ratio`` in the last
column but two is raw bytes / bytes on disk; the CPU columns are process CPU seconds per GB (all threads) of
tofile and of add_capture: a busy machine stretches wall times but hardly these. Lossless round trip and checksums are checked
on every archive written.

First it prints, for one frame on one thread, the speed of the frame hash (XXH3-128) next to SHA-256 and of
the archive's deflate (ISA-L) next to zlib's: the reasons for both choices, measured on the machine at hand.
Dated figures from past runs are in docs/benchmarks.md.

Run: ``python bench/archive_throughput.py [--frames 48] [--repeats 2] [--dir DIR] [--quick]``.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from labrig.archive.store_hdf5 import fsync_path  # the archive's own fsync: the baseline syncs as the archive does
from labrig.session import create_session, frames_checksum, open_session


def sensor_frames(n: int, h: int, w: int, *, rng: np.random.Generator) -> np.ndarray:
    """n noisy 12-bit frames of one scene; uint16, shape (n, h, w)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    shading = 900 + 500 * np.exp(-(((x - w / 2) / (0.6 * w)) ** 2 + ((y - h / 2) / (0.7 * h)) ** 2))
    texture = rng.normal(0.0, 1.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
    texture = np.kron(texture, np.ones((8, 8), np.float32))[:h, :w] * 40
    r2 = (x - 0.6 * w) ** 2 + (y - 0.45 * h) ** 2
    spot = 6000 * np.exp(-r2 / (2 * 15.0**2)) + 800 * np.exp(-np.sqrt(r2) / 60.0)
    mean_dn = (shading + texture + spot).astype(np.float32)
    gain_e_per_dn, read_dn, black = 2.0, 2.5, 64.0
    out = np.empty((n, h, w), np.uint16)
    for i in range(n):
        electrons = rng.poisson(np.maximum(mean_dn, 0) * gain_e_per_dn).astype(np.float32)
        dn = electrons / gain_e_per_dn + black + rng.normal(0.0, read_dn, (h, w)).astype(np.float32)
        out[i] = np.clip(np.rint(dn), 0, 4095).astype(np.uint16)
    return out


def time_codecs(frame: np.ndarray, *, repeats: int = 3) -> list[tuple[str, float]]:
    """Single-thread speed (MB/s of raw frame bytes, fastest of ``repeats``) of the archive's frame hash
    (XXH3-128) against SHA-256, and of its deflate (ISA-L, shuffled, level 1) against zlib's at the same level:
    why the archive hashes with XXH3 and compresses with ISA-L (labrig.archive.records, labrig.archive.h5layout)."""
    import zlib

    from labrig.archive.h5layout import deflate_chunk
    from labrig.archive.records import frame_digest

    shuffled = np.ascontiguousarray(frame.reshape(-1).view(np.uint8).reshape(-1, 2).T)
    runs = [("XXH3-128 (frame digest)", lambda: frame_digest(frame)),
            ("SHA-256", lambda: hashlib.sha256(frame.data).digest()),
            ("deflate ISA-L level 1 (shuffled)", lambda: deflate_chunk(frame)),
            ("deflate zlib level 1 (shuffled)", lambda: zlib.compress(shuffled.data, 1))]
    out = []
    for name, run in runs:
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - t)
        out.append((name, frame.nbytes / 1e6 / best))
    return out


def time_numpy(frames: np.ndarray, folder: Path, *, durable: bool) -> tuple[float, float]:
    """One ``tofile`` of all frames (fsync when durable): (wall s, CPU s)."""
    p = folder / "base.raw"
    t, c = time.perf_counter(), time.process_time()
    frames.tofile(p)
    if durable:
        fsync_path(p)
    out = time.perf_counter() - t, time.process_time() - c
    p.unlink()
    return out


def time_archive(frames: np.ndarray, folder: Path, *, compression: str, live: str, durable: bool,
                 per_capture: int, workers: int | None, checksum: str) -> tuple[float, float, float, int]:
    """One archive run: (add_capture wall s, add_capture CPU s, wall s with create and close, file size)."""
    n = frames.shape[0]
    pf_all = {"exposure_s": np.full(n, 0.01), "gain": np.ones(n), "timestamp": np.arange(n, dtype=float),
              "black_level": np.full(n, 64), "white_level": np.full(n, 4095), "laser_on": np.zeros(n, bool)}
    path = folder / "bench.h5"
    t0 = time.perf_counter()
    s = create_session(path, protocol="bench", protocol_text="", operator="bench", rig_toml="", steps=["s"],
                       compression=compression, live_compression=live, durable=durable, workers=workers,
                       checksum=checksum)
    s.begin_step("s")
    t_add = c_add = 0.0
    for i in range(0, n, per_capture):
        t, c = time.perf_counter(), time.process_time()
        s.add_capture("psf", frames[i:i + per_capture], {k: v[i:i + per_capture] for k, v in pf_all.items()},
                      sample=None, step="s")
        t_add += time.perf_counter() - t
        c_add += time.process_time() - c
    s.finish_step("s")
    s.close()
    t_all = time.perf_counter() - t0
    size = path.stat().st_size
    with open_session(path) as r:  # lossless and checksummed
        for j, c in enumerate(r.captures()):
            chunk = frames[j * per_capture:(j + 1) * per_capture]
            assert c.checksum == frames_checksum(chunk) and np.array_equal(c.frame(0), chunk[0])
    path.unlink()
    return t_add, c_add, t_all, size


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames in all (6 MiB each)")
    ap.add_argument("--per-capture", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--dir", default=None, help="folder on the disk to measure (default: a temporary one)")
    ap.add_argument("--quick", action="store_true", help="12 frames, 1 repeat (smoke test)")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.repeats = 12, 1
    rng = np.random.default_rng(1234)
    t = time.perf_counter()
    frames = sensor_frames(args.frames, 1536, 2048, rng=rng)
    mb = frames.nbytes / 1e6
    folder = Path(tempfile.mkdtemp(prefix="labrig-bench-", dir=args.dir))
    ncpu = os.cpu_count() or 1
    print(f"{datetime.date.today().isoformat()}: {args.frames} frames 1536x2048 uint16 (12-bit), {mb:.0f} MB, "
          f"captures of {args.per_capture}, folder {folder}, {ncpu} CPU(s); frames made in "
          f"{time.perf_counter() - t:.1f} s")
    print("\none frame, one thread (MB/s of raw frame bytes):")
    for name, mbs in time_codecs(frames[0]):
        print(f"  {name:<34} {mbs:8.0f}")
    # (file compression, live compression, gzip threads, checksum, durable); the default is the first
    configs = [("gzip", "none", None, "capture", True), ("none", "none", None, "capture", True),
               ("none", "none", None, "close", True), ("gzip", "none", None, "close", True),
               ("none", "none", None, "capture", False), ("none", "none", None, "close", False),
               ("gzip", "none", None, "capture", False), ("gzip", "gzip", 1, "capture", False),
               ("gzip", "gzip", None, "capture", False), ("lzf", "lzf", None, "capture", False),
               ("scaleoffset", "scaleoffset", None, "capture", False)]
    try:
        rows = []
        for final, live, workers, checksum, durable in configs:
            # baseline and archive alternate, and each keeps its fastest run: the machine's load changes
            base = add = total = base_cpu = add_cpu = float("inf")
            for _ in range(args.repeats):
                b, bc = time_numpy(frames, folder, durable=durable)
                a, ac, t, size = time_archive(frames, folder, compression=final, live=live, durable=durable,
                                              per_capture=args.per_capture, workers=workers,
                                              checksum=checksum)
                base, base_cpu, add, add_cpu, total = min(base, b), min(base_cpu, bc), min(add, a), \
                    min(add_cpu, ac), min(total, t)
            thr = f" x{workers or min(8, ncpu)}" if "gzip" in (final, live) else ""
            gb = frames.nbytes / 1e9
            hashed = ", hash@close" if checksum == "close" else ""
            rows.append((f"{live} -> {final}{thr}{hashed}", durable, mb / base, mb / add, base / add, mb / total,
                         base / total, frames.nbytes / size, base_cpu / gb, add_cpu / gb))
        print()
        print(f"{'archive (live -> file)':<30} {'durable':<8} {'numpy MB/s':>10} {'add_capture MB/s':>16} "
              f"{'ratio':>6} {'+close MB/s':>12} {'ratio':>6} {'compression':>11} {'CPU s/GB numpy':>14} "
              f"{'archive':>8}")
        for label, durable, base_mbs, mbs, ratio, mbs_all, ratio_all, comp_ratio, bcpu, acpu in rows:
            print(f"{label:<30} {'yes' if durable else 'no':<8} {base_mbs:10.0f} {mbs:16.0f} {ratio:6.2f} "
                  f"{mbs_all:12.0f} {ratio_all:6.2f} {comp_ratio:10.2f}x {bcpu:14.2f} {acpu:8.2f}")
        print("\nratio: numpy tofile time / the archive's time for the same bytes, same folder, same durability"
              " (fsync when durable), fastest of the alternating repeats.\nlive: compression as each capture is "
              "committed; file: compression in SESSION.h5 after close(); xN: gzip threads;\nhash@close: "
              "checksum='close' (XXH3-128 while consolidating, not in add_capture). First row: the default.")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
