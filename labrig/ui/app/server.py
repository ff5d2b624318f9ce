"""The app's local server: a Starlette application served by uvicorn, a JSON API and the page's assets, which
ship in this package (``labrig/ui/app/static``; nothing from a CDN).

One module (~720 lines, much of it this API's description): the guard and every route it stands in front of are
read together when the security rules below are checked; the work behind the routes lives in
:mod:`~labrig.ui.app.state`, :mod:`~labrig.ui.app.saving` and :mod:`~labrig.ui.app.reference`.

Security (docs/app.md, "Security"), enforced by :class:`Guard` in front of every request before any route runs:
it binds to 127.0.0.1 unless told otherwise; a random token in the printed URL is required on every request (the
first load moves it into a ``SameSite=Strict; HttpOnly`` cookie, so later requests and image data carry it); the
Host header must name the bound address (against DNS rebinding); only the package's assets and the opened
input's views are served; every request body is validated (bad JSON or out-of-range values: 400 with a message,
never a traceback).

API (JSON unless said):

``GET /api/info``
    The image, its prepared state (skin, noise, ICA and policy basis, the default), the skin's density
    scatter on the plane orthogonal to (1, 1, 1), the ICA history, ``saved``: the decision an earlier
    save left for this input (or null), ``saved_runs``: the ICA runs that decision kept which this opening has
    not run again, and ``reference``: the hemoglobin direction measured by pressure blanching
    (:mod:`labrig.ui.app.reference`; ``record`` or null, and ``reason`` when null).
``GET /api/view?name=diffuse|skin|density``
    A fixed view, binary (see :func:`pack_views`); ``density``: the level-0 skin box's densities (``f64x3``) and
    skin pixels (``u8``), of which the page makes a basis' maps as ``/api/render`` does.
``POST /api/render`` ``{"basis": {"melanin": [R,G,B], "hemoglobin": [R,G,B]}, "edit": {...}, "level": 0|1,
"views": [...]}``
    The maps of the basis and the edited preview, binary, with their numbers (``"pixels": false``: the maps'
    numbers without their pixels, which the page makes itself from the ``density`` view).
    With ``"compose": true`` (``"base"``: and A), a level's edited preview comes with the parts of a JND change,
    ``compose_w`` (and ``compose_a``) as 16-bit codes (``u16x3``, times ``scale``) and ``"compose": {"B": ...}``.
``POST /api/jnd`` ``{"basis": ..., "level": 0|1}``
    The JND steps that level's previews use for the basis (``{"steps": {...}}``; null where there are none).
``POST /api/check`` ``{"basis": ...}``
    The physical check, condition and angles to the ICA and default vectors (and, with a hemoglobin reference,
    ``reference``: its angles to the user's, the ICA and the default b_H).
``POST /api/reference`` ``{"file": {...a basis JSON's content...}, "name": "basis.json"}``
    Show that file's ``"hemoglobin_reference"`` as the third handle; the reference as in ``/api/info``.
``POST /api/region`` ``{"region": [r0, r1, c0, c1]}`` or ``{"brush": {"radius": R, "strokes": [[[row, col], ...],
...]}}``
    ICA on that rectangle of the skin, or on the skin's core inside the painted strokes (full-resolution pixels,
    :mod:`labrig.region_mask`); the run, this opening's runs and the run's ``index`` in the region history.
``POST /api/export`` ``{"basis": ..., "edit": ..., "name": "out.png"}``
    The full-resolution edit written next to the basis JSON (``labrig translucency --basis FILE`` reads it) and
    a sidecar JSON with the settings and the command that reproduces the export.
``POST /api/save`` ``{"basis": ..., "edit": ..., "run": i}``
    Keep the decision (:mod:`labrig.ui.app.saving`), appended to the save history: into the session's
    ``/analysis/app/<sample>/save-NNN`` and ``/analysis/app/<sample>`` (the latest; its writer lock held for the
    write only; 409 with a message when another process holds it, nothing written), or for an image beside the
    outputs (``STEM.app.basis.json``, ``STEM.app.json`` with the reproducing command, ``STEM.app.region.png`` for a
    painted region, and the same in ``STEM.app-history/NNN.*``). The hemoglobin reference, when there is one, is
    kept with it.

``"run"`` (render, check, export and save; optional): the index of the region history's selected run (the saved
runs of ``saved_runs``, then this opening's ``runs``); the ICA angles are to that run and a hand-made basis is
saved with its region. Without it: the latest run.
``POST /api/save-basis`` ``{"basis": ..., "name": "basis.json"}``
    The basis JSON alone.
"""

from __future__ import annotations

import importlib.resources
import json
import math
import os
import secrets
import socket
import struct
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from labrig.errors import ConfigError, LabrigError
from labrig.ui.app.saving import json_safe
from labrig.ui.app.state import AppState, EditSettings, angle_deg, check_vector, plane_from_vector, unit3

__all__ = ["AppServer", "Guard", "ServerThread", "make_app", "make_server", "url_of", "pack_views", "to_srgb8", "ASSETS"]

#: The assets the page needs, served from the package by name only.
ASSETS = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
          "app.css": "text/css; charset=utf-8"}

MAX_BODY = 1 << 20
COOKIE = "labrig_app_token"

_SRGB_LUT = None


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> 8-bit sRGB codes (IEC 61966-2-1 curve) through a 16384-entry table."""
    global _SRGB_LUT
    if _SRGB_LUT is None:
        v = np.linspace(0.0, 1.0, 16384)
        s = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)  # IEC 61966-2-1, eq. for sRGB'
        _SRGB_LUT = np.round(s * 255.0).astype(np.uint8)
    # the same indices as np.clip(np.nan_to_num(linear) * 16383 + 0.5, 0, 16383).astype(int32), in one buffer
    # (a preview's box: 8 -> 3 ms at load 7)
    t = np.multiply(linear, 16383.0, dtype=np.float64)
    t += 0.5
    np.nan_to_num(t, copy=False, nan=0.5)
    np.clip(t, 0, 16383, out=t)
    return _SRGB_LUT[t.astype(np.int32)]


def _rgba(rgb8: np.ndarray) -> np.ndarray:
    h, w = rgb8.shape[:2]
    out = np.empty((h, w, 4), dtype=np.uint8)
    out[..., :3] = rgb8
    out[..., 3] = 255
    return out


def _gray(a: np.ndarray, on: np.ndarray, lo: float, hi: float) -> np.ndarray:
    g = np.clip((a - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    rgb = np.repeat((g * 255.0 + 0.5).astype(np.uint8)[..., None], 3, axis=2)
    rgb[~on] = (28, 30, 44)
    return rgb


def _u16(a: np.ndarray) -> tuple[np.ndarray, float]:
    """``a`` (>= 0) as 16-bit codes of ``a / scale`` (rounded) and the scale (the largest value over 65535)."""
    top = float(np.max(a)) if a.size else 0.0
    scale = top / 65535.0 if top > 0 and math.isfinite(top) else 1.0
    q = np.empty(a.shape, dtype=np.uint16)
    np.rint(np.clip(np.nan_to_num(a) / scale, 0.0, 65535.0), out=q, casting="unsafe")
    return q, scale


def pack_views(header: dict[str, Any], views: list[tuple[str, np.ndarray, dict[str, Any]]]) -> bytes:
    """``uint32 LE n`` + ``n`` bytes of JSON header + the views' RGBA bytes, in order; the header lists
    each view's name, width, height, byte offset (after the header) and where it goes (``x``, ``y``: its
    top-left column and row in its preview level, of ``factor`` full-resolution pixels per pixel)."""
    meta, off, blobs = [], 0, []
    for name, rgba, where in views:
        b = np.ascontiguousarray(rgba).tobytes()
        meta.append({"name": name, "width": int(rgba.shape[1]), "height": int(rgba.shape[0]), "offset": off,
                     "x": 0, "y": 0, "factor": 1, **where})
        off += len(b)
        blobs.append(b)
    head = json.dumps({**header, "views": meta}, allow_nan=False).encode()
    head += b" " * (-(len(head) + 4) % 4)
    return struct.pack("<I", len(head)) + head + b"".join(blobs)


class BadRequest(Exception):
    """A request the app refuses with 400 and this message."""


class Conflict(Exception):
    """A request the app cannot do now (409 and this message), e.g. the session's lock is held elsewhere."""


class AppServer:
    """The app's state and the request handling around one :class:`AppState`."""

    def __init__(self, state: AppState, *, out_dir: str, token: str | None = None, host: str = "127.0.0.1",
                 hemoglobin_reference: str | None = None) -> None:
        self.state = state
        self.out_dir = out_dir
        self.token = token or secrets.token_urlsafe(24)
        self.host = host
        self.port = 0
        self.bench_results: list[Any] = []
        self.bench_event = threading.Event()
        self.save_lock = threading.Lock()  # one save at a time (a double click must not race for the session's lock)
        from labrig.ui.app.saving import find_saved

        #: what an earlier save left for this input (labrig.ui.app.saving), offered by the page
        self.saved: dict[str, Any] | None = find_saved(state, out_dir)
        from labrig.ui.app.reference import at_open

        #: the third handle (labrig.ui.app.reference): ``hemoglobin_reference`` (a basis JSON or SESSION.h5; an
        #: error when unreadable), else the opened session's blanching (fails soft: none, with the reason), else
        #: the record an earlier save kept
        self.reference = at_open(state.path, hemoglobin_reference)
        if self.reference.record is None:
            self.reference = self._saved_reference() or self.reference

    def _saved_reference(self) -> Any:
        """The hemoglobin reference record the latest save kept (source "saved"), or None."""
        from labrig.ui.app.reference import Reference, check_record

        kept = (self.saved or {}).get("hemoglobin_reference")
        if not isinstance(kept, dict) or not isinstance(kept.get("record"), dict):
            return None
        where = self.saved.get("analysis") or self.saved.get("sidecar") or "the saved decision"  # type: ignore[union-attr]
        try:
            return Reference(check_record(kept["record"], where), None, "saved", kept.get("file") or where)
        except LabrigError:
            return None

    # ---------------------------------------------------------------- helpers
    def basis(self, body: dict) -> tuple[np.ndarray, np.ndarray]:
        b = body.get("basis")
        if not isinstance(b, dict):
            raise BadRequest('"basis" must be {"melanin": [R, G, B], "hemoglobin": [R, G, B]}')
        try:
            return unit3(b.get("melanin"), "basis.melanin"), unit3(b.get("hemoglobin"), "basis.hemoglobin")
        except LabrigError as err:
            raise BadRequest(str(err)) from None

    def edit(self, body: dict) -> EditSettings:
        try:
            return EditSettings.from_mapping(body.get("edit", {}))
        except LabrigError as err:
            raise BadRequest(str(err)) from None

    def check(self, bm: np.ndarray, bh: np.ndarray, run: dict[str, Any] | None = None) -> dict[str, Any]:
        """The physical check and the angles to the ICA run (``run``, the page's current region, else the latest
        run) and to the defaults."""
        st = self.state
        ica = run if run is not None else st.runs[-1].as_dict()
        out = check_vector(bm, bh)
        out["to_default_deg"] = {"melanin": angle_deg(bm, st.default.melanin), "hemoglobin": angle_deg(bh, st.default.hemoglobin)}
        if ica.get("melanin") is not None and ica.get("hemoglobin") is not None:
            out["to_ica_deg"] = {"melanin": angle_deg(bm, np.array(ica["melanin"])),
                                 "hemoglobin": angle_deg(bh, np.array(ica["hemoglobin"]))}
        out["plane"] = {"melanin": plane_from_vector(bm), "hemoglobin": plane_from_vector(bh)}
        ref = self.reference.angles(bh, ica.get("hemoglobin"), st.default.hemoglobin)
        if ref is not None:
            out["reference"] = ref
        return out

    def earlier_runs(self) -> list[dict[str, Any]]:
        """The ICA runs the saved decision kept that this opening has not run (labrig.ui.app.saving.earlier_runs)."""
        from labrig.ui.app.saving import earlier_runs

        return earlier_runs(self.saved, self.state)

    def all_runs(self) -> list[dict[str, Any]]:
        """The region history as the page lists it: the saved runs (:meth:`earlier_runs`), then this opening's."""
        return [*self.earlier_runs(), *(r.as_dict() for r in self.state.runs)]

    def current_run(self, body: dict) -> dict[str, Any] | None:
        """``"run"``: the index in :meth:`all_runs` of the run the page has selected (its region history's
        current entry), or absent/null."""
        i = body.get("run")
        if i is None:
            return None
        runs = self.all_runs()
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(runs):
            raise BadRequest(f'"run" must be the index of an ICA run of the region history, 0..{len(runs) - 1}')
        return runs[i]

    def _name(self, body: dict, key: str, default: str, exts: tuple[str, ...]) -> str:
        name = body.get(key, default)
        if not isinstance(name, str) or not name or os.path.basename(name) != name or name.startswith("."):
            raise BadRequest(f'"{key}" must be a plain file name (no folder), e.g. {default}')
        if not name.lower().endswith(exts):
            raise BadRequest(f'"{key}" must end with one of {", ".join(exts)}')
        return os.path.join(self.out_dir, name)

    # ---------------------------------------------------------------- routes
    def get_info(self) -> dict[str, Any]:
        from labrig.ui.app.saving import is_session

        info = self.state.info()
        info["out_dir"] = self.out_dir
        info["input_kind"] = "session" if is_session(self.state.path) else "image"
        info["saved"] = self.saved
        info["saved_runs"] = self.earlier_runs()
        info["reference"] = self.reference.as_dict()
        return json_safe(info)

    def get_view(self, name: str) -> bytes:
        lv = self.state.levels[0]
        where = {"factor": lv.factor}
        if name == "diffuse":
            return pack_views({}, [("diffuse", _rgba(to_srgb8(lv.prep.rgb)), where)])
        if name == "skin":
            g = (np.clip(lv.prep.skin.weight, 0, 1) * 255 + 0.5).astype(np.uint8)
            return pack_views({}, [("skin", _rgba(np.repeat(g[..., None], 3, axis=2)), where)])
        if name == "density":
            # the densities the maps are made of (AppState.maps), on the skin box: the page makes a basis'
            # maps from them as post_render does (float64, little-endian), and ``on``, the skin (1) or not (0)
            r0, r1, c0, c1 = lv.box
            at = {**where, "x": c0, "y": r0}
            return pack_views({}, [("density", np.ascontiguousarray(lv.density[r0:r1, c0:c1], dtype="<f8"),
                                    {**at, "format": "f64x3"}),
                                   ("on", lv.on[r0:r1, c0:c1].astype(np.uint8), {**at, "format": "u8"})])
        raise BadRequest(f"no view {name!r}: diffuse, skin or density")

    def post_render(self, body: dict) -> bytes:
        bm, bh = self.basis(body)
        e = self.edit(body)
        level = body.get("level", 0)
        if level not in (0, 1):
            raise BadRequest('"level" must be 0 (about 1 MP) or 1 (about 0.25 MP)')
        want = body.get("views", ["edited", "melanin", "hemoglobin", "shading"])
        if not (isinstance(want, list) and set(want) <= {"edited", "melanin", "hemoglobin", "shading"}):
            raise BadRequest('"views" must list some of edited, melanin, hemoglobin, shading')
        pixels = body.get("pixels", True)
        if pixels not in (False, True):
            raise BadRequest('"pixels" must be true or false (false: the maps\' numbers without their pixels)')
        compose = body.get("compose", False)
        if compose not in (False, True, "base"):
            raise BadRequest('"compose" must be false, true (the parts of a JND change) or "base" (with A as well)')
        st = self.state
        t0 = time.perf_counter()
        views: list[tuple[str, np.ndarray, dict[str, Any]]] = []
        ranges: dict[str, list[float]] = {}
        stats: dict[str, dict[str, float]] = {}
        extra: dict[str, Any] = {}
        mlv = body.get("map_level", 0)
        if mlv not in (0, 1):
            raise BadRequest('"map_level" must be 0 or 1')
        if any(v != "edited" for v in want):
            maps = st.maps(mlv, bm, bh)
            mv = st.levels[mlv]
            r0, r1, c0, c1 = mv.box
            on = mv.on[r0:r1, c0:c1]
            where = {"x": c0, "y": r0, "factor": mv.factor}
            for k in ("melanin", "hemoglobin", "shading"):
                if k in want:
                    vals = maps[k][on]
                    lo, hi = (float(v) for v in np.percentile(vals, [1, 99])) if vals.size else (0.0, 1.0)
                    ranges[k] = [lo, hi]
                    stats[k] = {"mean": float(vals.mean()) if vals.size else 0.0,
                                "std": float(vals.std()) if vals.size else 0.0}
                    if pixels:
                        views.append((k, _rgba(_gray(maps[k], on, lo, hi)), where))
        t_maps = time.perf_counter() - t0
        if "edited" in want:
            try:
                img = st.preview(level, bm, bh, e)
            except LabrigError as err:
                raise BadRequest(f"the edit failed: {err}") from None
            ev = st.levels[level]
            where = {"x": ev.box[2], "y": ev.box[0], "factor": ev.factor}
            views.insert(0, ("edited", _rgba(to_srgb8(img)), where))
            if compose:
                parts = st.compose(level, bm, bh, e, base=compose == "base")
                if parts is not None:
                    a, w, bmat = parts
                    extra["compose"] = {"B": bmat.tolist()}
                    for name, arr in (("compose_w", w), ("compose_a", a)):
                        if arr is None:
                            continue
                        q, scale = _u16(arr)
                        views.append((name, q, {**where, "format": "u16x3", "scale": scale}))
        t_all = time.perf_counter() - t0
        header = {"level": level, "map_level": mlv, "factor": st.levels[level].factor, "ranges": ranges, "stats": stats,
                  "check": self.check(bm, bh, self.current_run(body)), "server_ms": {"maps": 1e3 * t_maps, "total": 1e3 * t_all}}
        header.update(extra)
        return pack_views(json_safe(header), views)

    def post_jnd(self, body: dict) -> dict[str, Any]:
        """The JND steps the previews of ``level`` use for the basis (``{"steps": {...} | null}``): with a
        render's ``compose`` parts the page makes a JND change's pixels itself."""
        bm, bh = self.basis(body)
        level = body.get("level", 0)
        if level not in (0, 1):
            raise BadRequest('"level" must be 0 (about 1 MP) or 1 (about 0.25 MP)')
        return {"steps": self.state.jnd_steps(level, bm, bh)}

    def post_check(self, body: dict) -> dict[str, Any]:
        bm, bh = self.basis(body)
        return json_safe(self.check(bm, bh, self.current_run(body)))

    def post_region(self, body: dict) -> dict[str, Any]:
        """ICA on a drawn rectangle (``"region"``) or a painted region (``"brush"``: ``{"radius": R, "strokes":
        [[[row, col], ...], ...]}`` in full-resolution pixels, labrig.region_mask)."""
        if "brush" in body:
            try:
                run = self.state.brush_ica(body["brush"])
            except LabrigError as err:
                raise BadRequest(str(err)) from None
        else:
            r = body.get("region")
            if not (isinstance(r, list) and len(r) == 4 and all(isinstance(v, int) and not isinstance(v, bool)
                                                                for v in r)):
                raise BadRequest('"region" must be four integers [r0, r1, c0, c1] (rows, columns; end exclusive), or '
                                 'give "brush": {"radius": R, "strokes": [[[row, col], ...], ...]}')
            try:
                run = self.state.region_ica(tuple(r))  # type: ignore[arg-type]
            except LabrigError as err:
                raise BadRequest(str(err)) from None
        return json_safe({"run": run.as_dict(), "runs": [x.as_dict() for x in self.state.runs],
                          "index": len(self.all_runs()) - 1})

    def post_reference(self, body: dict) -> dict[str, Any]:
        """A basis JSON's content with a ``"hemoglobin_reference"`` record (the page's "open reference..."): it
        becomes the third handle."""
        from labrig.ui.app.reference import from_json

        name = body.get("name", "the file")
        if not isinstance(name, str) or len(name) > 255:
            raise BadRequest('"name" must be the file\'s name (a text)')
        if "file" not in body:
            raise BadRequest('"file" must be the content of a basis JSON that labrig hemoglobin-reference -o wrote')
        try:
            self.reference = from_json(body["file"], os.path.basename(name) or "the file")
        except LabrigError as err:
            raise BadRequest(str(err)) from None
        return json_safe(self.reference.as_dict())

    def basis_json(self, bm: np.ndarray, bh: np.ndarray) -> dict[str, Any]:
        return {"melanin": [float(v) for v in bm / np.linalg.norm(bm)],
                "hemoglobin": [float(v) for v in bh / np.linalg.norm(bh)]}

    def post_save_basis(self, body: dict) -> dict[str, Any]:
        bm, bh = self.basis(body)
        path = self._name(body, "name", "basis.json", (".json",))
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.basis_json(bm, bh), fh, indent=1)
        return {"basis": path}

    def post_save(self, body: dict) -> dict[str, Any]:
        """Keep the decision (labrig.ui.app.saving.save); the lock held elsewhere is a Conflict."""
        from labrig.ui.app.saving import SaveRefused, save

        bm, bh = self.basis(body)
        e = self.edit(body)
        try:
            with self.save_lock:
                rec = save(self.state, bm, bh, e, self.out_dir, earlier=self.earlier_runs(),
                           current=self.current_run(body), reference=self.reference)
        except SaveRefused as err:
            raise Conflict(str(err)) from None
        from labrig.ui.app.saving import find_saved

        earlier = self.earlier_runs()
        # the save history as a reopened app reads it, with the new save at its end
        again = find_saved(self.state, self.out_dir)
        saves = again.get("saves", []) if again is not None and "error" not in again else []
        self.saved = {**rec, "saves": saves}
        return json_safe({**self.saved, "saved_runs": earlier})

    def post_export(self, body: dict) -> dict[str, Any]:
        from labrig.imageio import write_image

        bm, bh = self.basis(body)
        e = self.edit(body)
        st = self.state
        out = self._name(body, "name", "app-export.png", (".png", ".tif", ".tiff", ".jpg", ".jpeg"))
        if os.path.abspath(out) == os.path.abspath(st.path):
            raise BadRequest("the export would replace the input; choose another name")
        stem = os.path.splitext(out)[0]
        basis_path, sidecar = stem + ".basis.json", stem + ".json"
        saved = self.basis_json(bm, bh)
        with open(basis_path, "w", encoding="utf-8") as fh:
            json.dump(saved, fh, indent=1)
        # the vectors exactly as --basis FILE reads them back
        rbm, rbh = np.array(saved["melanin"]), np.array(saved["hemoglobin"])
        t0 = time.perf_counter()
        try:
            image = st.export_array(rbm, rbh, e)
        except LabrigError as err:
            raise BadRequest(f"the edit failed: {err}") from None
        enc = st.output_encoding(out)
        rep = write_image(out, image, encoding=enc, pixel_mm=st.pixel_mm,
                          metadata=None if st.img is None else st.img.metadata)
        from labrig.region_mask import write_mask
        from labrig.ui.app.saving import classify, command
        from labrig.ui.app.state import run_mask

        ref = self.reference.vector
        c = classify(st, rbm, rbh, self.earlier_runs(), self.current_run(body), ref)
        region: list[int] | str | None = c["region"]
        mask = None if c["run"] is None else run_mask(c["run"], (st.h, st.w))
        if mask is not None:  # a painted region: its mask beside the export, named by --region
            region = stem + ".region.png"
            write_mask(region, mask)
        cmd = command(st, out, basis_path, e, region)
        info = {"input": st.path, "output": out, "basis": saved, "basis_file": basis_path,
                "basis_source": c["basis_source"], "melanin_source": c["melanin_source"],
                "hemoglobin_source": c["hemoglobin_source"], "region": c["region"],
                "region_kind": None if c["run"] is None else c["run"].get("kind"),
                "brush": None if c["run"] is None else c["run"].get("brush"),
                "region_file": region if mask is not None else None,
                "hemoglobin_reference": None if self.reference.record is None else
                {k: v for k, v in self.reference.as_dict().items() if k != "reason"},
                "edit": json_safe(vars(e)) if hasattr(e, "__dict__") else None, "source_psf": st.source_text,
                "pixel_mm": st.pixel_mm, "region_runs": [r.as_dict() for r in st.runs],
                "command": cmd, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        from labrig import __version__

        info["labrig_version"] = __version__
        with open(sidecar, "w", encoding="utf-8") as fh:
            json.dump(json_safe(info), fh, indent=1)
        return json_safe({"output": out, "basis": saved, "basis_file": basis_path, "sidecar": sidecar, "command": cmd,
                        "seconds": time.perf_counter() - t0, "clipped_low": rep.n_below_zero,
                        "clipped_high": rep.n_above_one})

    def post_bench(self, body: dict) -> dict[str, Any]:
        self.bench_results.append(body)
        self.bench_event.set()
        return {"ok": True}


def _asset(name: str) -> bytes:
    return importlib.resources.files("labrig.ui.app").joinpath("static", name).read_bytes()


#: Headers on every response: nothing cached, no type sniffing, the page may load only its own assets.
SECURITY_HEADERS = [(b"cache-control", b"no-store"), (b"x-content-type-options", b"nosniff"),
                    (b"content-security-policy", b"default-src 'self'; img-src 'self' data: blob:"),
                    (b"referrer-policy", b"no-referrer")]


def _json_bytes(code: int, obj: Any) -> tuple[int, bytes]:
    return code, json.dumps(obj, allow_nan=False).encode()


class Guard:
    """ASGI middleware in front of the whole application: the Host header and the token are checked before any
    route runs, and every response gets :data:`SECURITY_HEADERS`. Only HTTP (and the server's lifespan) passes."""

    def __init__(self, app: Any, server: AppServer) -> None:
        self.app = app
        self.server = server

    def allowed_host(self, host: str) -> bool:
        s = self.server
        names = {f"127.0.0.1:{s.port}", f"localhost:{s.port}", f"{s.host}:{s.port}".lower(), f"[::1]:{s.port}",
                 f"[{s.host}]:{s.port}".lower()}
        return host.strip().lower() in names

    def token_ok(self, request: Any) -> bool:
        s = self.server
        given = (request.query_params.get("token") or request.headers.get("x-labrig-token")
                 or request.cookies.get(cookie_name(s)) or request.cookies.get(COOKIE))
        return bool(given) and secrets.compare_digest(str(given).encode(), s.token.encode())

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] == "lifespan":
            return await self.app(scope, receive, send)
        if scope["type"] != "http":  # no websockets (uvicorn runs with ws="none")
            return
        from starlette.requests import Request

        request = Request(scope)
        if not self.allowed_host(request.headers.get("host", "")):
            return await _send_json(send, 403, {"error": "the Host header does not name this app's address"})
        if not self.token_ok(request):
            return await _send_json(send, 403, {"error": "a valid token is required: open the URL the app printed"})

        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


async def _send_json(send: Callable, code: int, obj: Any) -> None:
    _, body = _json_bytes(code, obj)
    await send({"type": "http.response.start", "status": code,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *SECURITY_HEADERS]})
    await send({"type": "http.response.body", "body": body})


def cookie_name(server: AppServer) -> str:
    """The token's cookie, one per port (cookies ignore ports: two apps on one machine keep their own)."""
    return f"{COOKIE}_{server.port}"


async def _read_body(request: Any) -> dict:
    n = request.headers.get("content-length")
    if n is not None:
        try:
            if int(n) > MAX_BODY:
                raise BadRequest(f"the request body is larger than {MAX_BODY} bytes")
        except ValueError:
            raise BadRequest("bad Content-Length") from None
    raw = bytearray()
    async for chunk in request.stream():
        raw += chunk
        if len(raw) > MAX_BODY:
            raise BadRequest(f"the request body is larger than {MAX_BODY} bytes")
    try:
        body = json.loads(bytes(raw).decode("utf-8") or "{}")
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BadRequest(f"the request body is not valid JSON: {err}") from None
    if not isinstance(body, dict):
        raise BadRequest("the request body must be a JSON object")
    return body


def make_app(server: AppServer) -> Any:
    """The ASGI application: the routes of the module docstring behind :class:`Guard`."""
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.exceptions import HTTPException
    from starlette.requests import Request
    from starlette.responses import JSONResponse, Response
    from starlette.routing import Route

    def error(code: int, msg: str) -> Response:
        return JSONResponse({"error": msg}, status_code=code)

    def respond(result: Any) -> Response:
        if isinstance(result, bytes):
            return Response(result, media_type="application/octet-stream")
        return Response(json.dumps(result, allow_nan=False).encode(), media_type="application/json")

    async def guarded(work: Callable[[], Any]) -> Response:
        """Run ``work`` in a worker thread (the numerics must not hold up the event loop); map labrig's errors to
        400/409 with their message, anything else to 500 with a one-line message (the traceback goes to the
        terminal, never to the page)."""
        try:
            return respond(await run_in_threadpool(work))
        except (BadRequest, LabrigError) as err:
            return error(400, str(err))
        except Conflict as err:
            return error(409, str(err))
        except OSError as err:
            return error(500, f"{err.strerror or err} ({err.filename or 'a file'})")
        except Exception as err:  # never a traceback to the page; the terminal gets it
            traceback.print_exc(file=sys.stderr)
            return error(500, f"internal error: {type(err).__name__}: {err}")

    async def index(request: Request) -> Response:
        r = Response(_asset("index.html"), media_type=ASSETS["index.html"])
        r.set_cookie(cookie_name(server), server.token, path="/", httponly=True, samesite="strict")
        return r

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in ASSETS:
            return error(404, f"no asset {name!r}")
        return Response(_asset(name), media_type=ASSETS[name])

    async def info(request: Request) -> Response:
        return await guarded(server.get_info)

    async def view(request: Request) -> Response:
        name = request.query_params.get("name", "")
        return await guarded(lambda: server.get_view(name))

    def post(method: Callable[[dict], Any]) -> Callable:
        async def endpoint(request: Request) -> Response:
            try:
                body = await _read_body(request)
            except BadRequest as err:
                return error(400, str(err))
            return await guarded(lambda: method(body))
        return endpoint

    routes = [Route("/", index, methods=["GET"]), Route("/index.html", index, methods=["GET"]),
              Route("/static/{name:path}", static, methods=["GET"]),
              Route("/api/info", info, methods=["GET"]), Route("/api/view", view, methods=["GET"])]
    for path, method in (("/api/render", server.post_render), ("/api/check", server.post_check),
                         ("/api/region", server.post_region), ("/api/export", server.post_export),
                         ("/api/save", server.post_save), ("/api/save-basis", server.post_save_basis),
                         ("/api/reference", server.post_reference), ("/api/jnd", server.post_jnd),
                         ("/api/bench", server.post_bench)):
        routes.append(Route(path, post(method), methods=["POST"]))

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        if exc.status_code == 405:
            return error(405, f"{request.url.path} does not take {request.method}")
        if exc.status_code == 404:
            return error(404, f"no such page {request.url.path!r}")
        return error(exc.status_code, str(exc.detail))

    async def crash(request: Request, exc: Exception) -> Response:
        traceback.print_exception(exc, file=sys.stderr)
        return error(500, f"internal error: {type(exc).__name__}")

    app = Starlette(routes=routes, exception_handlers={HTTPException: http_error, Exception: crash})
    return Guard(app, server)


class ServerThread:
    """uvicorn serving :func:`make_app` on a socket bound at construction (so the port is known before serving):
    :meth:`serve_forever` blocks (in the main thread Ctrl+C stops it), :meth:`shutdown` stops it from another
    thread, :meth:`server_close` releases the socket."""

    def __init__(self, server: AppServer, port: int = 0) -> None:
        import uvicorn

        family = socket.AF_INET6 if ":" in server.host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((server.host, port))
        except OSError as err:
            self.sock.close()
            raise ConfigError(f"cannot listen on {server.host}:{port}: {err.strerror or err}", source="--host/--port") from None
        # no Nagle delay (accepted sockets inherit the option on Linux): uvicorn writes a response's headers and
        # its body apart, and without it a small body waited for the client's delayed ACK, 40-44 ms per JSON
        # answer (/api/check 44 ms -> 1 ms, measured from a Python client)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.listen(128)
        server.port = int(self.sock.getsockname()[1])
        self.app = server
        config = uvicorn.Config(make_app(server), log_config=None, log_level="warning", access_log=False,
                                lifespan="off", ws="none", proxy_headers=False, server_header=False,
                                timeout_graceful_shutdown=5)
        self.uvicorn = uvicorn.Server(config)
        self.done = threading.Event()
        self.done.set()

    def serve_forever(self) -> None:
        self.done.clear()
        try:
            self.uvicorn.run(sockets=[self.sock])
        finally:
            self.done.set()

    def shutdown(self, timeout: float = 10.0) -> None:
        self.uvicorn.should_exit = True
        self.done.wait(timeout)

    def server_close(self) -> None:
        self.sock.close()


def make_server(app: AppServer, port: int = 0) -> ServerThread:
    """Bind (port 0: any free one) and return the server; ``app.port`` is set to the bound port."""
    return ServerThread(app, port)


def url_of(app: AppServer) -> str:
    host = app.host if ":" not in app.host else f"[{app.host}]"
    return f"http://{host}:{app.port}/?token={app.token}"
