"""Benchmark: the app's latency as the browser sees it, from an input event to the new pixels painted.

Question (issue 17, item 5): a basis or JND change <= 50 ms at a 1-megapixel preview; a translucency change
<= 100 ms at 0.25 MP while dragging and <= 300 ms at 1 MP after release; median and p95.

How: the app's server runs in this process on the shipped astronaut portrait resized to 1000 x 1000 px
(exactly 1 MP, so the release preview is the full image and the drag preview is 500 x 500 = 0.25 MP; the pixel
pitch halves to 0.125 mm/px so the skin's physical size is the portrait's). Debian's ``chromium`` opens the
page headless with ``&bench=N``: the page's own script (labrig/ui/app/static/app.js, ``bench``) fires each
change through the handlers a person's input goes through (the scatter's setBasis, a slider's ``input`` and
``change`` events), and times from the event to the task after the next animation frame that follows the
``putImageData`` of the new pixels (the frame that shows them), then posts the figures back to the server.
Each change waits for the previous one's pixels (no overlap).

Rows: ``basis -> maps`` (a b_M nudge: the melanin/hemoglobin/shading maps at 1 MP), ``basis -> edited``
(the same nudge: the edited preview at 1 MP), ``JND -> edited`` (a hemoglobin slider release, 1 MP),
``scale drag`` (the translucency slider moving: 0.25 MP), ``scale release`` (1 MP). Beside each median: the server's own time, and when (from the event) the response had
arrived and the pixels were put, so the rest up to the total is the wait for the frame that shows them.

Run: ``python bench/app_latency.py`` (``--n 10`` for a quick run; ``--json FILE`` writes the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

TARGETS_MS = {"basis_maps": 50, "basis_edited": 50, "jnd": 50, "scale_drag": 100, "scale_release": 300}
LABELS = {"basis_maps": "basis -> maps (1 MP)", "basis_edited": "basis -> edited (1 MP)",
          "jnd": "JND -> edited (1 MP)", "scale_drag": "scale drag (0.25 MP)", "scale_release": "scale release (1 MP)"}


def make_image(folder: str, size: int) -> str:
    import cv2

    from labrig.ui.photos import photo_path

    src = photo_path("astronaut")
    if src is None:
        raise SystemExit("needs scikit-image (it ships the astronaut portrait)")
    img = cv2.imread(src, cv2.IMREAD_COLOR)
    out = os.path.join(folder, f"astronaut_{size}.png")
    cv2.imwrite(out, cv2.resize(img, (size, size), interpolation=cv2.INTER_CUBIC))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=30, help="changes of each kind [30]")
    ap.add_argument("--size", type=int, default=1000, help="image side, px [1000: 1 MP]")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()

    from labrig.ui import photos
    from labrig.ui.app.server import AppServer, make_server, url_of
    from labrig.ui.app.state import AppState

    tmp = tempfile.mkdtemp(prefix="labrig-app-bench-")
    path = make_image(tmp, args.size)
    t0 = time.perf_counter()
    state = AppState(path, source_psf=photos.SOURCE_PSF, pixel_mm=photos.PIXEL_MM * 512 / args.size,
                     log=lambda *a: None)
    t_prep = time.perf_counter() - t0
    app = AppServer(state, out_dir=tmp)
    srv = make_server(app, 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = url_of(app) + f"&bench={args.n}"
    cmd = [args.chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
           f"--user-data-dir={os.path.join(tmp, 'profile')}", "--window-size=1600,1000", url]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not app.bench_event.wait(args.timeout):
            print(f"no result from the page within {args.timeout:g} s", file=sys.stderr)
            return 1
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        srv.shutdown()
        srv.server_close()
    res = app.bench_results[-1]
    lv = res.get("levels")
    print(f"image {state.w}x{state.h} ({state.w * state.h / 1e6:.2f} MP), prepare {t_prep:.1f} s; preview levels "
          + ", ".join(f"{v['width']}x{v['height']}" for v in lv) + f"; {args.n} changes of each kind; "
          f"{os.cpu_count()} CPU(s)")
    print(f"{'change':28s} {'median ms':>10s} {'p95 ms':>8s} {'target':>8s}  met   median ms of it: server, "
          "response in, pixels put")
    rows = {}
    for key, label in LABELS.items():
        v = np.asarray(res[key], dtype=float)
        med, p95 = float(np.median(v)), float(np.percentile(v, 95))
        rows[key] = {"median_ms": med, "p95_ms": p95, "target_ms": TARGETS_MS[key], "n": int(v.size)}
        parts = np.median(np.asarray(res["parts"][key], dtype=float), axis=0)
        rows[key]["median_parts_ms"] = {"server": parts[0], "response": parts[1], "put": parts[2]}
        print(f"{label:28s} {med:10.1f} {p95:8.1f} {TARGETS_MS[key]:8d}  {'yes' if p95 <= TARGETS_MS[key] else 'no ':4s}"
              f"  {parts[0]:6.1f} {parts[1]:6.1f} {parts[2]:6.1f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"rows": rows, "raw": res, "prepare_s": t_prep}, fh, indent=1)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
