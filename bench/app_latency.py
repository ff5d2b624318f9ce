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

Rows: ``basis -> maps, page's`` (a b_M nudge: the melanin/hemoglobin/shading maps the page makes itself from
the level-0 densities, 1 MP), ``basis -> maps, server's`` (the same nudge: the server's answer with the maps'
numbers and the check), ``basis -> edited`` (the same nudge: the edited preview at 1 MP), ``JND -> composed`` (a
hemoglobin slider release: the page's pixels composed from the parts of the basis, 1 MP; before it the bench waits
until the page has them, and prints that wait) and ``JND -> server's`` (the server's preview of that setting, which
follows), ``scale drag`` (the translucency slider moving: 0.25 MP), ``scale drag, same basis`` (its next step: the
level has the basis, a drag's steady state), ``scale release`` (1 MP), ``handle drag -> maps`` (page's: at 1 MP;
server's: its answer at ``map_level`` 1) and ``-> edited`` (a step of b_M's handle dragged, 0.25 MP; the next
round's nudge is its release). Each round nudges the basis first, so its scale drag is the first step of a drag
after a basis change (the 0.25 MP level meets that basis then). Beside each median: the server's own time (the
page's ``server_ms``: the edit, the maps and the sRGB conversion), the render handler's whole time (timed here
around ``AppServer.post_render``: with the check and the packing), and when (from the event) the request was sent,
its headers and its body had arrived, the views were unpacked and the pixels were put, so that headers - sent -
handler is the HTTP exchange, and the rest up to the total is the wait for the frame that shows the pixels (a frame
with nothing new to paint is timed too). ``--pages classic,new --runs K`` alternates the page as it is with
``&classic=1``, the page before it made maps and JND changes itself (the server's maps and JND previews only, the
same server), each run on a fresh state, and prints the range over the runs.

Then the same changes in-process (``--in-process-only``: these alone, no browser), on a fresh state so nothing
is served from the browser run's caches: each ``/api/render`` body the page sends goes to the server's own
handler (``AppServer.post_render``: the edit, the maps, the sRGB conversion and packing; no HTTP, no browser), and
beside each edited preview the uncached path it replaced (``labrig.retouch.retouch`` on the level's crop, the
same image) is timed on the same setting, so the speed-up is a ratio within one run. These figures are less sensitive to a shared machine's load than the browser's (the load averages are
printed with them). Last, where the server's part of a basis change goes (:func:`basis_parts`): more b_M nudges
with each part of the handler and the edit (:data:`PARTS`: the fill, the maps' spectra, the radii's probes, the
kernel tables and grids, the forward transforms, the JND parts, the sRGB conversion, the packing) timed in thread
CPU and wall ms per change.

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
from typing import Any

import numpy as np

TARGETS_MS = {"basis_maps": 50, "basis_maps_server": 50, "basis_edited": 50, "jnd": 50, "jnd_exact": 50, "scale_drag": 100, "scale_drag_steady": 100,
              "scale_release": 300, "basis_drag_maps": 50, "basis_drag_maps_server": 50, "basis_drag_edited": 50}
LABELS = {"basis_maps": "basis -> maps, page's (1 MP)", "basis_maps_server": "basis -> maps, server's",
          "basis_edited": "basis -> edited (1 MP)",
          "jnd": "JND -> composed (1 MP)", "jnd_exact": "JND -> server's (1 MP)", "scale_drag": "scale drag (0.25 MP)",
          "scale_drag_steady": "scale drag, same basis", "scale_release": "scale release (1 MP)",
          "basis_drag_maps": "handle drag -> maps, page's", "basis_drag_maps_server": "handle drag -> maps, server's",
          "basis_drag_edited": "handle drag -> edited (0.25 MP)"}
#: In-process rows with no browser twin.
EXTRA: dict[str, str] = {}
#: The page's render requests in one bench round, in order: the requests of each change (row, views, level: the
#: edited preview's ``level`` or the maps' ``map_level``); a change's two requests may arrive in either order.
ROUND = [(("basis_maps_server", "maps", 0), ("basis_edited", "edited", 0)), (("jnd_exact", "edited", 0),),
         (("scale_drag", "edited", 1),), (("scale_drag_steady", "edited", 1),), (("scale_release", "edited", 0),),
         (("basis_drag_maps_server", "maps", 1), ("basis_drag_edited", "edited", 1))]


def make_image(folder: str, size: int) -> str:
    import cv2

    from labrig.ui.photos import photo_path

    src = photo_path("astronaut")
    if src is None:
        raise SystemExit("needs scikit-image (it ships the astronaut portrait)")
    img = cv2.imread(src, cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"cannot read {src}")
    out = os.path.join(folder, f"astronaut_{size}.png")
    cv2.imwrite(out, cv2.resize(img, (size, size), interpolation=cv2.INTER_CUBIC))
    return out


def _stats(v: list[float]) -> tuple[float, float]:
    a = np.asarray(v, dtype=float)
    return float(np.median(a)), float(np.percentile(a, 95))


def in_process(path: str, size: int, n: int, out_dir: str) -> dict:
    """The browser bench's changes sent straight to the server's render handler, with the uncached edit
    (retouch on the level's crop) timed beside each edited preview."""
    import dataclasses
    import math

    from labrig.retouch import retouch
    from labrig.ui import photos
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState, EditSettings, plane_from_vector, vector_from_plane

    st = AppState(path, source_psf=photos.SOURCE_PSF, pixel_mm=photos.PIXEL_MM * 512 / size, log=lambda *a: None)
    app = AppServer(st, out_dir=out_dir)
    basis = {"melanin": [float(v) for v in st.ica_choice.melanin],
             "hemoglobin": [float(v) for v in st.ica_choice.hemoglobin]}
    edit: dict = {"scale": 2.0, "melanin": 0.0, "hemoglobin": 0.0, "shading": 0.0, "max_gain": 2.0}
    maps_views, edited_view = ["melanin", "hemoglobin", "shading"], ["edited"]

    cpu: dict[str, list[float]] = {}
    sent_base: list[bool] = []
    composed: list[Any] = [None]

    def timed(key: str, fn: Any) -> float:
        c, t = time.process_time(), time.perf_counter()
        fn()
        cpu.setdefault(key, []).append(1e3 * (time.process_time() - c))
        return 1e3 * (time.perf_counter() - t)

    def render(level: int, views: list[str], key: str = "") -> float:
        maps = views == maps_views  # the page asks for the maps at map_level, as for the edited preview at level
        body = {"basis": basis, "edit": dict(edit), "level": 0 if maps else level, "map_level": level if maps else 0,
                "views": views}
        if maps:  # as the page asks: it makes the maps' pixels itself
            body["pixels"] = False
        ckey = (tuple(basis["melanin"]), tuple(basis["hemoglobin"]), edit.get("scale"), edit.get("max_gain"))
        if not maps and level == 0 and ckey != composed[0]:
            # as the page asks: with the parts of a JND change (A once), unless it has those of this basis and edit
            body["compose"] = True if sent_base else "base"
            sent_base.append(True)
            composed[0] = ckey
        return timed(key, lambda: app.post_render(body))

    def uncached(level: int, key: str = "") -> float:
        lv = st.levels[level]
        e = EditSettings.from_mapping(dict(edit))
        bm, bh = np.array(basis["melanin"]), np.array(basis["hemoglobin"])
        prep = dataclasses.replace(lv.crop, basis=st.choice(bm / np.linalg.norm(bm), bh / np.linalg.norm(bh)))
        return timed("uncached " + key, lambda: retouch(prep, st.source, st.target(e), lv.pixel_mm,
                                                         edits=e.edits(), max_gain=e.max_gain))

    render(0, maps_views)
    render(0, edited_view)  # the page's first paint
    # made in the page: the JND change composed, the maps
    labels = {k: v for k, v in {**LABELS, **EXTRA}.items() if k not in ("jnd", "basis_maps", "basis_drag_maps")}
    rows: dict[str, list[float]] = {k: [] for k in labels}
    base: dict[str, list[float]] = {k: [] for k in labels if k not in ("basis_maps_server", "basis_drag_maps_server")}
    load0 = os.getloadavg()
    for i in range(n):
        p1, p2 = plane_from_vector(basis["melanin"])
        d = (-1 if i % 2 else 1) * 0.002 * (i + 1)
        basis["melanin"] = [float(v) for v in vector_from_plane(p1 + d, p2)]
        rows["basis_maps_server"].append(render(0, maps_views, "basis_maps_server"))
        rows["basis_edited"].append(render(0, edited_view, "basis_edited"))
        base["basis_edited"].append(uncached(0, "basis_edited"))
        edit["hemoglobin"] = round(0.1 * (i + 1), 1)
        rows["jnd_exact"].append(render(0, edited_view, "jnd_exact"))
        base["jnd_exact"].append(uncached(0, "jnd_exact"))
        edit["scale"] = math.exp(round(math.log(2) + 0.01 * (i + 1), 4))
        rows["scale_drag"].append(render(1, edited_view, "scale_drag"))
        base["scale_drag"].append(uncached(1, "scale_drag"))
        edit["scale"] = math.exp(round(math.log(2) + 0.01 * (i + 1) + 0.005, 4))
        rows["scale_drag_steady"].append(render(1, edited_view, "scale_drag_steady"))
        base["scale_drag_steady"].append(uncached(1, "scale_drag_steady"))
        edit["scale"] = math.exp(round(math.log(2) - 0.01 * (i + 1), 4))
        rows["scale_release"].append(render(0, edited_view, "scale_release"))
        base["scale_release"].append(uncached(0, "scale_release"))
        p1, p2 = plane_from_vector(basis["melanin"])
        basis["melanin"] = [float(v) for v in vector_from_plane(p1, p2 + (-1 if i % 2 else 1) * 0.001 * (i + 1))]
        rows["basis_drag_maps_server"].append(render(1, maps_views, "basis_drag_maps_server"))
        rows["basis_drag_edited"].append(render(1, edited_view, "basis_drag_edited"))
        base["basis_drag_edited"].append(uncached(1, "basis_drag_edited"))
    load1 = os.getloadavg()
    print(f"in-process (server's render handler, no HTTP): {n} changes of each kind; load average "
          f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end ({os.cpu_count()} CPUs)")
    print("wall ms (median, p95) and the process' CPU ms (median, all its threads: less sensitive to the load)")
    print(f"{'change':28s} {'median':>8s} {'p95':>8s} {'cpu':>6s}   uncached edit: median, p95, cpu; median ratio")
    out: dict[str, Any] = {"load_start": load0, "load_end": load1, "rows": {}}
    for key, label in labels.items():
        med, p95 = _stats(rows[key])
        c_med = float(np.median(cpu[key]))
        line = f"{label:28s} {med:8.1f} {p95:8.1f} {c_med:6.1f}"
        row: dict[str, Any] = {"median_ms": med, "p95_ms": p95, "cpu_median_ms": c_med, "raw": rows[key]}
        if key in base:
            bmed, bp95 = _stats(base[key])
            bc = float(np.median(cpu["uncached " + key]))
            ratio = float(np.median(np.asarray(base[key]) / np.asarray(rows[key])))
            line += f"   {bmed:8.1f} {bp95:8.1f} {bc:6.1f};  x{ratio:.1f}"
            row.update({"uncached_median_ms": bmed, "uncached_p95_ms": bp95, "uncached_cpu_median_ms": bc,
                        "median_speedup": ratio, "uncached_raw": base[key]})
        out["rows"][key] = row
        print(line)
    m = max(4, n // 2)
    parts = basis_parts(app, basis, edit, m)
    print(f"where the render handler's time goes in a basis change (1 MP, edited preview and W; {m} more b_M nudges; "
          f"load {os.getloadavg()[0]:.1f}), ms per change: thread CPU, wall (a part includes those indented under it)")
    for label, v in parts.items():
        print(f"  {label:36s} {v['cpu_ms']:6.1f} {v['wall_ms']:6.1f}  ({v['calls']:g} calls)")
    out["basis_parts"] = parts
    return out


#: The parts of the server's basis change timed by :func:`basis_parts` (module, attribute, label), outermost first:
#: a part's time includes those listed after it that it calls.
PARTS = [("labrig.ui.app.server", "AppServer.post_render", "render handler"),
         ("labrig.analysis.edit_cache", "SkinEditCache._edit", "  the edit"),
         ("labrig.analysis.edit_cache", "SkinEditCache._basis", "    basis: components, fill, maps"),
         ("labrig.analysis.edit_cache", "push_pull_fill", "      push-pull fill"),
         ("labrig.analysis.edit_cache", "SkinEditCache._change", "    change: 4 maps, 6 channels"),
         ("labrig.analysis.edit_cache", "_new_map", "      maps' noise, radial spectra"),
         ("labrig.analysis.edit_cache", "SkinEditCache._channels", "      channels"),
         ("labrig.analysis.edit_cache", "probe_pad_px", "        radii (probes)"),
         ("labrig.analysis.edit_cache", "kernel_table", "        kernel tables"),
         ("labrig.analysis.edit_cache", "kernel_grid", "        kernel grids"),
         ("labrig.analysis.edit_cache", "_Map.forward", "        forward transforms"),
         ("labrig.analysis.edit_cache", "SkinEditCache.compose_parts", "  JND parts (W)"),
         ("labrig.ui.app.server", "_u16", "  W as 16-bit codes"),
         ("labrig.ui.app.server", "to_srgb8", "  sRGB"),
         ("labrig.ui.app.server", "pack_views", "  packing")]


def basis_parts(app: Any, basis: dict, edit: dict, n: int) -> dict[str, dict[str, float]]:
    """Where the server's part of a basis change goes: ``n`` more b_M nudges at level 0 (the edited preview with
    the JND parts, as the page asks), each part of :data:`PARTS` timed (thread CPU and wall, ms per change)
    by wrapping it for these changes only (restored after). 0.15 s between changes: the JND steps' thread runs
    then, as it does while the page paints."""
    import functools
    import importlib

    from labrig.ui.app.state import plane_from_vector, vector_from_plane

    got: dict[str, list[tuple[float, float]]] = {label: [] for _, _, label in PARTS}
    saved = []
    for mod_name, attr, label in PARTS:
        owner: Any = importlib.import_module(mod_name)
        name = attr
        if "." in attr:
            cls, name = attr.split(".")
            owner = getattr(owner, cls)
        fn = owner.__dict__[name]
        saved.append((owner, name, fn))

        def timed(*a: Any, _fn: Any = fn, _label: str = label, **k: Any) -> Any:
            c, t = time.thread_time(), time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                got[_label].append((1e3 * (time.thread_time() - c), 1e3 * (time.perf_counter() - t)))

        setattr(owner, name, functools.wraps(fn)(timed))
    try:
        for i in range(n):
            p1, p2 = plane_from_vector(basis["melanin"])
            basis["melanin"] = [float(v) for v in vector_from_plane(p1 + (-1 if i % 2 else 1) * 0.0013 * (i + 1), p2)]
            app.post_render({"basis": basis, "edit": dict(edit), "level": 0, "map_level": 0, "views": ["edited"],
                             "compose": True})
            time.sleep(0.15)
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)
    return {label: {"cpu_ms": sum(v[0] for v in got[label]) / n, "wall_ms": sum(v[1] for v in got[label]) / n,
                    "calls": len(got[label]) / n} for _, _, label in PARTS}


def _handler_times(calls: list[tuple[str, int, float]], n: int) -> dict[str, list[float]]:
    """Each row's render handler times: the page's first paint (maps and edited at level 0, in either order), then
    ``n`` rounds of :data:`ROUND`'s requests (a change's maps and edited requests in either order); empty where the
    requests do not follow that pattern."""
    out: dict[str, list[float]] = {k: [] for group in ROUND for k, _, _ in group}
    per_round = sum(len(g) for g in ROUND)
    seq = calls[2:2 + per_round * n]
    if len(seq) < per_round * n or sorted(c[:2] for c in calls[:2]) != [("edited", 0), ("maps", 0)]:
        return {}
    at = 0
    for _ in range(n):
        for group in ROUND:
            got = sorted(seq[at:at + len(group)], key=lambda c: c[0] != "maps")
            at += len(group)
            for (key, kind, level), c in zip(group, got, strict=True):
                if c[:2] != (kind, level):
                    return {}
                out[key].append(c[2])
    return out


def browser_run(args: Any, path: str, tmp: str, page: str) -> dict[str, Any] | None:
    """One run of the page's bench in chromium on a fresh state (no cache from an earlier run); ``page``: "new"
    (the page as it is) or "classic" (``&classic=1``: the server's maps and JND previews only, the page before it
    made them itself). Prints its table and returns its figures (None if the page gave none)."""
    from labrig.ui import photos
    from labrig.ui.app.server import AppServer, make_server, url_of
    from labrig.ui.app.state import AppState

    t0 = time.perf_counter()
    state = AppState(path, source_psf=photos.SOURCE_PSF, pixel_mm=photos.PIXEL_MM * 512 / args.size,
                     log=lambda *a: None)
    t_prep = time.perf_counter() - t0
    app = AppServer(state, out_dir=tmp)
    calls: list[tuple[str, int, float]] = []  # (views, level, ms) of each render request, in order of arrival
    handler = app.post_render

    def timed_render(body: dict) -> bytes:
        t = time.perf_counter()
        try:
            return handler(body)
        finally:
            kind = "edited" if "edited" in body.get("views", []) else "maps"
            level = body.get("level", 0) if kind == "edited" else body.get("map_level", 0)
            calls.append((kind, level, 1e3 * (time.perf_counter() - t)))

    app.post_render = timed_render  # type: ignore[method-assign]
    srv = make_server(app, 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = url_of(app) + f"&bench={args.n}" + ("&classic=1" if page == "classic" else "")
    profile = tempfile.mkdtemp(prefix="profile-", dir=tmp)
    cmd = [args.chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
           f"--user-data-dir={profile}", "--window-size=1600,1000", url]
    load_start = os.getloadavg()[0]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not app.bench_event.wait(args.timeout):
            print(f"no result from the page within {args.timeout:g} s", file=sys.stderr)
            return None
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
    print(f"page {page!r}: image {state.w}x{state.h} ({state.w * state.h / 1e6:.2f} MP), prepare {t_prep:.1f} s; "
          "preview levels " + ", ".join(f"{v['width']}x{v['height']}" for v in lv) + f"; {args.n} changes of each "
          f"kind; {os.cpu_count()} CPU(s); load average {load_start:.1f} at the start")
    per_row = _handler_times(calls, args.n)
    print(f"{'change':32s} {'median ms':>10s} {'p95 ms':>8s} {'target':>8s}  met   median ms of it: server, "
          "handler; from the event: sent, headers in, body in, unpacked, pixels put")
    rows: dict[str, dict[str, Any]] = {}
    for key, label in LABELS.items():
        v = np.asarray(res[key], dtype=float)
        med, p95 = float(np.median(v)), float(np.percentile(v, 95))
        rows[key] = {"median_ms": med, "p95_ms": p95, "target_ms": TARGETS_MS[key], "n": int(v.size)}
        parts = np.median(np.asarray(res["parts"][key], dtype=float), axis=0)
        hnd = float(np.median(per_row[key])) if per_row.get(key) else float("nan")
        rows[key]["median_parts_ms"] = {"server": parts[0], "handler": hnd, "response": parts[1], "put": parts[2],
                                        "sent": parts[4], "headers": parts[5], "unpacked": parts[6]}
        print(f"{label:32s} {med:10.1f} {p95:8.1f} {TARGETS_MS[key]:8d}  {'yes' if p95 <= TARGETS_MS[key] else 'no ':4s}"
              f"  {parts[0]:6.1f} {hnd:6.1f} {parts[4]:6.1f} {parts[5]:6.1f} {parts[1]:6.1f} {parts[6]:6.1f} "
              f"{parts[2]:6.1f}")
    if res.get("compose_wait"):
        cw = np.asarray(res["compose_wait"], dtype=float)
        print(f"JND composed in the page in {sum(map(bool, res['jnd_composed']))} of {len(res['jnd_composed'])} changes; "
              f"before each, the wait for its parts after the basis' preview was painted: median {np.median(cw):.1f} ms, "
              f"max {cw.max():.1f} ms")
    if res.get("idle_frame"):
        fr = np.asarray(res["idle_frame"], dtype=float)
        print(f"a frame with nothing new to paint (the page's afterPaint alone): median {np.median(fr):.1f} ms, "
              f"p95 {np.percentile(fr, 95):.1f} ms")
    if not per_row:
        print("(handler times left out: the page's render requests were not the bench's rounds)")
    load_end = os.getloadavg()[0]
    print(f"load average at the end of the run: {load_end:.1f}")
    print()
    return {"page": page, "rows": rows, "raw": res, "prepare_s": t_prep, "load_start": load_start,
            "load_end": load_end}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=30, help="changes of each kind [30]")
    ap.add_argument("--size", type=int, default=1000, help="image side, px [1000: 1 MP]")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--pages", default="new", help="pages to run, in turn: new (as it is), classic (the server's "
                    "maps and JND previews only: the baseline) [new]; e.g. classic,new")
    ap.add_argument("--runs", type=int, default=1, help="rounds of --pages, alternated [1]")
    ap.add_argument("--in-process-only", action="store_true", help="only the in-process figures (no browser)")
    args = ap.parse_args()
    pages = [p.strip() for p in args.pages.split(",") if p.strip()]
    if not pages or any(p not in ("new", "classic") for p in pages):
        ap.error("--pages takes new and/or classic, comma-separated")

    tmp = tempfile.mkdtemp(prefix="labrig-app-bench-")
    path = make_image(tmp, args.size)
    runs: list[dict[str, Any]] = []
    if not args.in_process_only:
        for _ in range(args.runs):
            for page in pages:
                r = browser_run(args, path, tmp, page)
                if r is None:
                    return 1
                runs.append(r)
        if len(runs) > 1:
            print("over the runs: the range of the medians / of the p95s, ms")
            for page in pages:
                mine = [r for r in runs if r["page"] == page]
                print(f"page {page!r} ({len(mine)} runs, load {min(r['load_start'] for r in mine):.1f}-"
                      f"{max(r['load_end'] for r in mine):.1f})")
                for key, label in LABELS.items():
                    med = [r["rows"][key]["median_ms"] for r in mine]
                    p95 = [r["rows"][key]["p95_ms"] for r in mine]
                    print(f"  {label:32s} {min(med):6.0f}-{max(med):<6.0f} / {min(p95):6.0f}-{max(p95):<6.0f}")
            print()
    res_ip = in_process(path, args.size, args.n, tmp)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"runs": runs, "in_process": res_ip}, fh, indent=1)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
