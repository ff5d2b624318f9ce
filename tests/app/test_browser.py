"""The page in a real browser: Playwright for Python driving Debian's headless ``chromium`` (/usr/bin/chromium, no
browser download; skipped with the reason where chromium or playwright is missing).

What a person does, through real mouse and keyboard input: the page loads and paints every view; a handle dragged
on the scatter changes the basis and the maps (their numbers are the server's for that basis); a rectangle drawn on
the image re-runs ICA on those rows and columns; a slider changes the edit and the preview; the export writes the
file; save keeps the decision (in the session's /analysis, refused with a message and nothing lost while another
process holds its lock); the app reopened offers the saved basis and lists the ICA runs it kept; a request without
the token is refused; a hemoglobin reference opened on the page is drawn as a third handle, "use as b_H" moves the
hemoglobin handle onto it and Ctrl+Z undoes that; a stroke painted with the brush re-runs ICA on those pixels, the
region history steps back and forward ([ and ]) with each region's score, and saves append to a listed history.

Screenshots of each state go to ``$LABRIG_APP_SCREENSHOTS`` when set, else to the test run's
``tmp_path_factory`` folder ``app-screenshots*`` (printed); the assertions are on structure and values, never on
pixels of the screenshots.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)
TIMEOUT_MS = 90_000

# Both request channels idle and at least one more paint since `n` (the page's own record of paints).
SETTLED = """(n) => !channels.maps.busy && !channels.maps.next && !channels.edited.busy && !channels.edited.next
                    && S.latency.length > n"""
# A digest of a view's pixels, to see that a view changed (not compared with any reference image).
DIGEST = """(name) => { const c = canvasOf(name), d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
                       let h = 0; for (let i = 0; i < d.length; i += 7) h = (h * 31 + d[i]) >>> 0; return h; }"""


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]' installs it)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    env = os.environ.get("LABRIG_APP_SCREENSHOTS")
    folder = Path(env) if env else tmp_path_factory.mktemp("app-screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    print(f"app screenshots: {folder}")
    return folder


def _open(browser, server, shots=None, name=None):
    from labrig.ui.app.server import url_of

    # bypass_csp: Playwright's string predicates need eval, which the page's CSP (default-src 'self') forbids
    ctx = browser.new_context(viewport={"width": 1400, "height": 900}, bypass_csp=True)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url_of(server))
    page.wait_for_function("document.body.dataset.ready === '1'", timeout=TIMEOUT_MS)
    assert errors == [], errors
    if shots is not None:
        _shot(page, shots, name)
    return ctx, page


def _shot(page, shots, name):
    page.screenshot(path=str(shots / name), full_page=True)


def _settle(page, n):
    page.wait_for_function(SETTLED, arg=n, timeout=TIMEOUT_MS)


def _status(page, needle):
    page.wait_for_function("(t) => document.getElementById('status').textContent.includes(t)", arg=needle,
                           timeout=TIMEOUT_MS)
    return page.inner_text("#status")


def _unit(v):
    a = np.asarray(v, dtype=float)
    return a / np.linalg.norm(a)


@pytest.mark.slow
def test_the_page_in_chromium(app, browser, shots, serve):
    from labrig.ui.app.server import AppServer, cookie_name

    ctx, page = _open(browser, app.server, shots, "01-loaded.png")
    # structure: six views of the preview's size, the vector table, the check, the ICA history, the numbers
    sizes = page.evaluate("() => [...document.querySelectorAll('.vp canvas')].map(c => [c.dataset.view, c.width, c.height])")
    lv = app.state.info()["levels"][0]
    assert {s[0] for s in sizes} == {"diffuse", "edited", "skin", "melanin", "hemoglobin", "shading"}
    assert all((w, h) == (lv["width"], lv["height"]) for _n, w, h in sizes)
    assert page.locator("#vectors tbody tr").count() == 6
    assert "condition" in page.inner_text("#check") and "ICA (latest run): score" in page.inner_text("#check")
    assert page.locator("#runs li").count() == len(app.state.runs)
    assert "mean" in page.inner_text("#range-melanin")
    assert "token=" not in page.url  # moved into the cookie, out of the address bar
    [cookie] = [c for c in ctx.cookies() if c["name"] == cookie_name(app.server)]
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["value"] == app.server.token

    # drag the b_M handle with the mouse: the basis, the maps and their numbers follow
    before = page.evaluate("() => ({ basis: structuredClone(S.basis), range: $('range-melanin').textContent })")
    # moving b_M rescales the melanin map only (its row of B^-1 stays orthogonal to b_H and (1, 1, 1)), and each
    # map is shown on its own 1..99 % range: the hemoglobin and shading maps are the ones that change shape
    maps0, edited0 = page.evaluate(DIGEST, "hemoglobin"), page.evaluate(DIGEST, "edited")
    x, y = page.evaluate("""() => { const { c, cx, cy, R } = scatterGeom(), r = c.getBoundingClientRect();
                                    const [p1, p2] = planeFromVec(S.basis.melanin);
                                    return [r.left + cx + p1 * R, r.top + cy - p2 * R]; }""")
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 12, y - 8, steps=4)
    page.mouse.move(x + 25, y - 15, steps=4)
    page.mouse.up()
    _settle(page, page.evaluate("() => S.latency.length") - 1)
    page.wait_for_function("() => !channels.maps.busy && !channels.edited.busy && !channels.edited.next", timeout=TIMEOUT_MS)
    after = page.evaluate("() => ({ basis: structuredClone(S.basis), range: $('range-melanin').textContent, "
                          "p: planeFromVec(S.basis.melanin), p0: null })")
    assert after["basis"]["hemoglobin"] == before["basis"]["hemoglobin"]
    turned = math.degrees(math.acos(min(1.0, float(_unit(after["basis"]["melanin"]) @ _unit(before["basis"]["melanin"])))))
    assert turned > 0.5, turned
    assert np.linalg.norm(after["basis"]["melanin"]) == pytest.approx(1.0, abs=1e-12)  # the convention: unit length
    assert after["range"] != before["range"]
    assert page.evaluate(DIGEST, "hemoglobin") != maps0 and page.evaluate(DIGEST, "edited") != edited0
    # the numbers shown are the server's for the page's basis
    code, data = app.client.post("/api/render", {"basis": after["basis"], "edit": page.evaluate("() => editBody(S.edit)"),
                                                 "level": 0, "views": ["melanin"]})
    assert code == 200
    n = int.from_bytes(data[:4], "little")
    head = json.loads(data[4:4 + n])
    lo, hi = head["ranges"]["melanin"]
    assert after["range"].startswith(f"{lo:.3f} .. {hi:.3f}")
    _shot(page, shots, "02-handle-dragged.png")

    # keyboard: H selects b_H, an arrow nudges it, Ctrl+Z undoes
    h0 = page.evaluate("() => S.basis.hemoglobin")
    page.locator("#scatter").focus()
    page.keyboard.press("h")
    page.keyboard.press("ArrowRight")
    assert page.evaluate("() => S.basis.hemoglobin") != h0
    page.keyboard.press("Control+z")
    assert page.evaluate("() => S.basis.hemoglobin") == h0
    page.wait_for_function("() => !channels.maps.busy && !channels.maps.next && !channels.edited.busy && !channels.edited.next",
                           timeout=TIMEOUT_MS)

    # draw a rectangle on the diffuse image: ICA runs on those rows and columns, the history grows
    runs0 = len(app.state.runs)
    page.click("#region-mode")
    h, w = app.state.h, app.state.w
    want = [round(0.13 * h), round(0.36 * h), round(0.34 * w), round(0.53 * w)]
    (x0, y0), (x1, y1) = page.evaluate("""(reg) => { const vp = document.querySelector('.vp'), r = vp.getBoundingClientRect();
        const k = S.info.width / S.dims.w;
        const at = (row, col) => [r.left + S.view.tx + (col / k) * S.view.s, r.top + S.view.ty + (row / k) * S.view.s];
        return [at(reg[0], reg[2]), at(reg[1], reg[3])]; }""", want)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move((x0 + x1) / 2, (y0 + y1) / 2, steps=3)
    page.mouse.move(x1, y1, steps=3)
    page.mouse.up()
    page.wait_for_function("(n) => S.info.runs.length === n + 1", arg=runs0, timeout=TIMEOUT_MS)
    page.click("#region-mode")
    assert len(app.state.runs) == runs0 + 1
    got = list(app.state.runs[-1].region)
    assert all(abs(a - b) <= 2 for a, b in zip(got, want, strict=True)), (got, want)  # a pixel's rounding each way
    assert page.locator("#runs li").count() == runs0 + 1
    assert f"rows {got[0]}..{got[1]}, cols {got[2]}..{got[3]}" in page.inner_text("#runs li:last-child")
    page.wait_for_function("() => !channels.maps.busy && !channels.maps.next", timeout=TIMEOUT_MS)
    _shot(page, shots, "03-region-ica.png")

    # a slider: the translucency scale; the label, the edit and the preview follow
    edited1 = page.evaluate(DIGEST, "edited")
    n = page.evaluate("() => S.latency.length")
    page.locator("#scale").fill("1")
    _settle(page, n)
    assert page.evaluate("() => S.edit.scale") == pytest.approx(math.e, rel=1e-9)
    assert page.inner_text("#scale-val") == f"{math.e:.3f}"
    assert page.evaluate(DIGEST, "edited") != edited1
    page.locator("#hemoglobin").fill("1.5")
    _settle(page, page.evaluate("() => S.latency.length") - 1)
    assert page.evaluate("() => S.edit.hemoglobin") == 1.5 and page.inner_text("#hemoglobin-val") == "1.5"
    _shot(page, shots, "04-slider.png")

    # export: the full-resolution file, its basis and sidecar with the page's settings
    page.fill("#export-name", "browser-export.png")
    page.click("#export")
    msg = _status(page, "wrote ")
    assert "reproduce: labrig translucency" in msg
    out = app.out / "browser-export.png"
    assert out.is_file()
    with open(app.out / "browser-export.json", encoding="utf-8") as fh:
        side = json.load(fh)
    basis = page.evaluate("() => S.basis")
    np.testing.assert_allclose(side["basis"]["melanin"], _unit(basis["melanin"]), rtol=1e-12)
    assert side["command"][side["command"].index("--hemoglobin") + 1] == "1.5"
    _shot(page, shots, "05-exported.png")

    # save (an image input: the basis JSON and the sidecar beside the outputs); the page says it is saved
    assert page.inner_text("#saved-state") == "unsaved changes"
    page.click("#save")
    assert "reproduce: labrig translucency" in _status(page, "saved ")
    assert page.inner_text("#saved-state") == "saved"
    saved = app.server.saved
    assert saved is not None and saved["saved_to"] == "files"
    np.testing.assert_allclose(saved["basis"]["hemoglobin"], _unit(basis["hemoglobin"]), rtol=1e-12)
    _shot(page, shots, "06-saved.png")
    ctx.close()

    # reopen (a new server on the same input, a new browser profile): the saved basis is found and offered
    again = AppServer(app.state, out_dir=str(app.out))
    with serve(again):
        ctx2, page2 = _open(browser, again, shots, "07-reopened.png")
        assert page2.evaluate("() => S.start") == "saved"
        assert page2.is_visible("#use-saved") and "manual basis" in page2.inner_text("#saved-line")
        b2 = page2.evaluate("() => S.basis")
        np.testing.assert_allclose(b2["melanin"], saved["basis"]["melanin"], rtol=1e-15)
        assert page2.evaluate("() => S.edit.hemoglobin") == 1.5
        ctx2.close()

    # without the token: refused, in the browser and for a plain request
    ctx3 = browser.new_context()
    page3 = ctx3.new_page()
    resp = page3.goto(f"http://127.0.0.1:{app.server.port}/")
    assert resp is not None and resp.status == 403 and "token" in page3.inner_text("body")
    r = ctx3.request.get(f"http://127.0.0.1:{app.server.port}/api/info")
    assert r.status == 403 and "token" in r.json()["error"]
    r = ctx3.request.get(f"http://127.0.0.1:{app.server.port}/api/info?token=wrong")
    assert r.status == 403
    _shot(page3, shots, "08-no-token.png")
    ctx3.close()


def test_session_save_lock_and_reopen_in_chromium(browser, shots, serve, skin_session):
    from labrig.session import open_session
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import AppState

    st = AppState(str(skin_session), source_psf=SKIN1, log=lambda *a: None)
    server = AppServer(st, out_dir=str(skin_session.parent))
    with serve(server):
        ctx, page = _open(browser, server, shots, "11-session-loaded.png")
        assert page.is_hidden("#use-saved") and page.inner_text("#saved-line") == ""
        server.post_region({"region": [8, 56, 8, 72]})  # a drawn region's ICA run: the saved history shows it on reopen
        page.click("#save")
        msg = _status(page, "saved the")
        assert "/analysis/app/skin" in msg and page.inner_text("#saved-state") == "saved"
        _shot(page, shots, "12-session-saved.png")
        # another process holds the writer lock: the save is refused with a message, the page keeps its state
        n = page.evaluate("() => S.latency.length")
        page.locator("#shading").fill("-2")
        _settle(page, n)
        holder = open_session(skin_session, "a")
        try:
            page.click("#save")
            msg = _status(page, "open for writing in another process")
            assert "nothing was saved" in msg and page.get_attribute("#status", "class") == "err"
            assert page.inner_text("#saved-state") == "unsaved changes"
            assert page.evaluate("() => S.edit.shading") == -2
            _shot(page, shots, "13-session-lock-held.png")
        finally:
            holder.close()
        with open_session(skin_session, "r") as s:
            _arrays, attrs = s.analysis("app/skin")
            assert attrs.get("edit.shading", 0.0) == 0.0  # the refused save wrote nothing
        page.click("#save")  # once the lock is free the same state is saved
        _status(page, "saved the")
        expect = page.evaluate("() => S.basis")
        ctx.close()
    with open_session(skin_session, "r") as s:
        _arrays, attrs = s.analysis("app/skin")
        assert attrs["edit.shading"] == -2.0
    # reopened: the saved basis and edit come back, from the session
    st2 = AppState(str(skin_session), source_psf=SKIN1, log=lambda *a: None)
    server2 = AppServer(st2, out_dir=str(skin_session.parent))
    with serve(server2):
        ctx2, page2 = _open(browser, server2, shots, "14-session-reopened.png")
        assert page2.evaluate("() => S.start") == "saved" and page2.is_visible("#use-saved")
        assert "/analysis/app/skin" in page2.inner_text("#saved-line")
        got = page2.evaluate("() => S.basis")
        np.testing.assert_allclose(got["melanin"], _unit(expect["melanin"]), rtol=1e-12)
        assert page2.evaluate("() => S.edit.shading") == -2
        assert page2.inner_text("#saved-state") == "saved"
        # the saved ICA history: the drawn region's run, which this opening has not run, listed as saved
        assert page2.locator("#runs li.saved").count() == 1
        assert "saved: rows 8..56, cols 8..72" in page2.inner_text("#runs li.saved")
        assert page2.locator("#runs li").count() == 1 + len(st2.runs)
        ctx2.close()


def test_hemoglobin_reference_handle_in_chromium(app, browser, shots, serve, tmp_path):
    """The third handle: none on an image (the page says why), a basis JSON with a "hemoglobin_reference" record
    opened with the page's control draws it (line and wedge) with its numbers; "use as b_H" puts the
    hemoglobin handle on it and Ctrl+Z undoes that."""
    from labrig.ui.app.server import AppServer
    from labrig.ui.app.state import plane_from_vector

    v = _unit([0.2056, 0.6700, 0.7133])  # the direction measured on the simulated rig (docs/hemoglobin_reference.md)
    p1, p2 = plane_from_vector(v)
    rec = {"hemoglobin": [float(x) for x in v], "handle": [p1, p2], "plane_angle_deg": math.degrees(math.atan2(p2, p1)),
           "plane_sigma_deg": 1.03, "sigma_deg": 0.66, "snr": 13.2, "warnings": ["a test warning"]}
    ref_file = tmp_path / "basis.json"
    ref_file.write_text(json.dumps({"melanin": [0.41, 0.36, 0.84], "hemoglobin": rec["hemoglobin"],
                                    "hemoglobin_reference": rec}), encoding="utf-8")
    server = AppServer(app.state, out_dir=str(tmp_path))
    with serve(server):
        ctx, page = _open(browser, server)
        assert page.is_hidden("#use-reference") and "image" in page.inner_text("#reference-line")
        assert page.evaluate("() => S.drawn.reference") is None
        page.set_input_files("#open-reference", str(ref_file))
        page.wait_for_function("() => S.drawn.reference && S.refAngles", timeout=TIMEOUT_MS)
        drawn = page.evaluate("""() => { const { c, cx, cy, R } = scatterGeom();
                                         return { ...S.drawn.reference, cx, cy, R }; }""")
        assert drawn["x"] == pytest.approx(drawn["cx"] + p1 * drawn["R"], abs=1e-9)
        assert drawn["y"] == pytest.approx(drawn["cy"] - p2 * drawn["R"], abs=1e-9)
        assert drawn["wedge_deg"] == pytest.approx([rec["plane_angle_deg"] - 1.03, rec["plane_angle_deg"] + 1.03])
        assert page.locator("#vectors tbody tr").count() == 7 and "Hb ref" in page.inner_text("#vectors")
        line = page.inner_text("#reference-line")
        assert "basis.json" in line and "SNR 13.2" in line and "a test warning" in line
        h0 = page.evaluate("() => S.basis.hemoglobin")
        assert f"angle to your b_H {_angle(h0, v):.2f}" in line
        _shot(page, shots, "21-hemoglobin-reference.png")
        # "use as b_H": the hemoglobin handle moves onto it; the maps follow; Ctrl+Z undoes it
        n = page.evaluate("() => S.latency.length")
        page.click("#use-reference")
        _settle(page, n)
        got = page.evaluate("() => planeFromVec(S.basis.hemoglobin)")
        assert got == pytest.approx([p1, p2], abs=1e-12)
        assert page.evaluate("() => S.refAngles.to_user_deg") == pytest.approx(0.0, abs=1e-6)
        _shot(page, shots, "22-reference-used.png")
        page.locator("#scatter").focus()
        page.keyboard.press("Control+z")
        assert page.evaluate("() => S.basis.hemoglobin") == h0
        ctx.close()


def _angle(a, b):
    return math.degrees(math.acos(min(1.0, float(_unit(a) @ _unit(b)))))


@pytest.mark.slow
def test_brush_region_and_region_history_in_chromium(own_runs, browser, shots, serve, tmp_path):
    """The region painted with the brush (real mouse strokes on the image), ICA on the painted skin, the region
    history's undo and redo (keys [ and ]) with each region's score shown and its vectors on the handles, and Save
    keeping the painted region in an appended history."""
    from labrig.region_mask import brush_mask
    from labrig.ui.app.server import AppServer

    app = own_runs  # the shared state's region history is given back after (other tests read its latest run)
    server = AppServer(app.state, out_dir=str(tmp_path))
    with serve(server):
        ctx, page = _open(browser, server)
        runs0 = len(app.state.runs)
        page.keyboard.press("b")
        assert page.inner_text("#brush-mode") == "Brush: paint" and page.is_disabled("#brush-run")
        page.fill("#brush-size", "10")
        asked = [(84.0, 182.0), (120.0, 215.0), (166.0, 262.0)]  # across the face (rows, columns)
        xy = page.evaluate("""(pts) => { const vp = document.querySelector('.vp'), r = vp.getBoundingClientRect();
            const k = S.info.width / S.dims.w;
            return pts.map(([row, col]) => [r.left + S.view.tx + (col / k) * S.view.s, r.top + S.view.ty + (row / k) * S.view.s]); }""",
                           asked)
        page.mouse.move(*xy[0])
        page.mouse.down()
        page.mouse.move(*xy[1], steps=6)
        page.mouse.move(*xy[2], steps=6)
        page.mouse.up()
        assert page.evaluate("() => S.paint.strokes.length") == 1
        assert page.locator(".vp svg.overlay polyline").count() == 6  # the stroke, drawn on every view
        _shot(page, shots, "31-brush-painted.png")
        page.reload()  # the tab closed and opened again: the strokes not yet run are still there
        page.wait_for_function("document.body.dataset.ready === '1'", timeout=TIMEOUT_MS)
        assert page.evaluate("() => S.paint.strokes.length") == 1 and not page.is_disabled("#brush-run")
        page.click("#brush-run")
        page.wait_for_function("(n) => S.info.runs.length === n + 1", arg=runs0, timeout=TIMEOUT_MS)
        run = app.state.runs[-1]
        assert run.kind == "brush" and run.brush is not None and run.brush["radius"] == 10
        assert run.score_deg is not None and run.score_deg > 0
        # the painted pixels are the stroke asked for (up to a screen pixel's rounding of each point)
        st = app.state
        want = brush_mask([asked], 10.0, (st.h, st.w))
        got = run.mask((st.h, st.w))
        assert np.count_nonzero(got & want) / np.count_nonzero(got | want) > 0.85
        assert run.pixels == np.count_nonzero(got)
        assert page.evaluate("() => S.paint.strokes.length") == 0 and page.is_disabled("#brush-run")
        last = page.inner_text("#runs li:last-child")
        assert "painted (1 stroke, radius 10 px" in last and f"{run.score_deg:.3f}" in last
        n = len(app.state.runs)
        assert f"region {n} of {n} (latest)" in page.inner_text("#region-pos")
        assert page.locator(".vp svg.overlay polyline").count() == 6  # now the run's region, in cyan
        page.wait_for_function("() => !channels.maps.busy && !channels.maps.next", timeout=TIMEOUT_MS)
        _shot(page, shots, "32-brush-ica.png")

        # the region history: [ goes back one region (its vectors on the handles, its score shown), ] forward
        prev = app.state.runs[-2]
        page.locator("#scatter").focus()
        k0 = page.evaluate("() => S.latency.length")
        page.keyboard.press("[")
        _settle(page, k0)
        np.testing.assert_allclose(page.evaluate("() => S.basis.melanin"), prev.melanin, rtol=1e-12)
        assert f"region {n - 1} of {n}:" in page.inner_text("#region-pos")
        assert f"ICA (region {n - 1} of {n}): score {prev.score_deg:.3f}" in page.inner_text("#check")
        assert page.locator("#runs li.current").count() == 1
        _shot(page, shots, "33-region-undo.png")
        k0 = page.evaluate("() => S.latency.length")
        page.keyboard.press("]")
        _settle(page, k0)
        np.testing.assert_allclose(page.evaluate("() => S.basis.hemoglobin"), run.hemoglobin, rtol=1e-12)
        assert "(latest)" in page.inner_text("#region-pos") and "ICA (latest run)" in page.inner_text("#check")

        # Save: the painted region's ICA basis, kept with its brush; a second save appends
        page.click("#save")
        _status(page, "saved ")
        assert server.saved["basis_source"] == "ica" and server.saved["region_kind"] == "brush"
        assert server.saved["brush"]["strokes"] == run.brush["strokes"]
        page.locator("#shading").fill("-1")
        page.click("#save")
        page.wait_for_function("() => document.querySelectorAll('#saves li').length === 2", timeout=TIMEOUT_MS)
        assert "(latest)" in page.inner_text("#saves li.latest") and "save 2" in page.inner_text("#saves li.latest")
        assert "painted region" in page.inner_text("#saves li:first-child")
        assert "save 2 of 2" in page.inner_text("#saved-line")
        _shot(page, shots, "34-saves.png")
        ctx.close()


IDLE = "() => !channels.maps.busy && !channels.maps.next && !channels.edited.busy && !channels.edited.next"


def test_request_order_and_no_stale_paint_in_chromium(app, browser, shots):
    """A basis change sends the edited request beside the maps request (not after the maps are painted); a handle's
    drag asks for both at 0.25 MP (level 1) and its release for 1 MP; a response held back until a newer basis's maps
    have come does not put its (older) numbers over theirs. The page's requests are held and let go through
    Playwright's routing, so the order is what the page sends, not what the server's timing makes of it."""
    from labrig.analysis.basis import default_basis

    ctx, page = _open(browser, app.server)
    sent: list[tuple[str, int]] = []
    held: list = []
    hold = {"maps": False, "edited": False}

    def route(r):
        body = json.loads(r.request.post_data or "{}")
        kind = "edited" if "edited" in body.get("views", []) else "maps"
        sent.append((kind, body["level"] if kind == "edited" else body["map_level"]))
        if hold[kind]:
            held.append((kind, r))
        else:
            r.continue_()

    def wait(cond, what):
        for _ in range(600):
            if cond():
                return
            page.wait_for_timeout(25)
        raise AssertionError(f"timed out waiting for {what}: sent {sent}, held {[k for k, _ in held]}")

    def release(kind):
        for k, r in [h for h in held if h[0] == kind]:
            held.remove((k, r))
            r.continue_()

    page.route("**/api/render", route)
    try:
        page.locator("#scatter").focus()
        page.keyboard.press("m")
        # 1. the maps' response held: the edited request is sent all the same
        hold["maps"] = True
        page.keyboard.press("ArrowRight")
        wait(lambda: ("edited", 0) in sent and any(k == "maps" for k, _ in held), "the edited request")
        assert sent[:2] in ([("maps", 0), ("edited", 0)], [("edited", 0), ("maps", 0)])
        assert [k for k, _ in held] == ["maps"]  # ... while the maps' response is still held back
        hold["maps"] = False
        release("maps")
        page.wait_for_function(IDLE, timeout=TIMEOUT_MS)

        # 2. a drag: both at level 1 while it moves, both at level 0 on release
        sent.clear()
        x, y = page.evaluate("""() => { const { c, cx, cy, R } = scatterGeom(), r = c.getBoundingClientRect();
                                        const [p1, p2] = planeFromVec(S.basis.melanin);
                                        return [r.left + cx + p1 * R, r.top + cy - p2 * R]; }""")
        page.mouse.move(x, y)
        page.mouse.down()
        page.mouse.move(x + 10, y - 6, steps=3)
        page.mouse.up()
        page.wait_for_function(IDLE, timeout=TIMEOUT_MS)
        assert ("maps", 1) in sent and ("edited", 1) in sent, sent
        assert [s for s in sent if s[0] == "maps"][-1] == ("maps", 0)
        assert [s for s in sent if s[0] == "edited"][-1] == ("edited", 0)
        assert page.evaluate("() => S.shown.maps > 0 && S.shown.edited > 0")

        # 3. no stale numbers: basis A's edited response held while A's maps, then basis B's maps, are painted; let
        # go, A's edited image is painted (the newest of its channel) but A's check does not replace B's
        sent.clear()
        hold["edited"] = True
        page.keyboard.press("ArrowRight")  # basis A
        wait(lambda: len(held) == 1 and sent.count(("maps", 0)) == 1, "basis A's requests")
        page.wait_for_function("() => !channels.maps.busy && !channels.maps.next", timeout=TIMEOUT_MS)
        basis_a = page.evaluate("() => structuredClone(S.basis.melanin)")
        page.keyboard.press("ArrowRight")  # basis B: its maps go through, its edited request waits behind A's
        wait(lambda: sent.count(("maps", 0)) == 2, "basis B's maps request")
        page.wait_for_function("() => !channels.maps.busy && !channels.maps.next", timeout=TIMEOUT_MS)
        basis_b = page.evaluate("() => structuredClone(S.basis.melanin)")
        shown_b = page.evaluate("() => S.shown.check")
        release("edited")  # A's edited response comes back
        page.wait_for_function("(n) => S.trace.some(t => t[0] === 'edited' && t[1] < n && t[3])", arg=shown_b,
                               timeout=TIMEOUT_MS)
        assert page.evaluate("() => S.shown.check") == shown_b  # A's check (older than B's maps) not shown
        dm = default_basis("d").melanin
        cell = page.inner_text("#vectors tbody tr:first-child td:last-child")

        def to_default(v):
            return f"{math.degrees(math.acos(min(1.0, float(_unit(v) @ _unit(dm))))):.2f}"

        assert to_default(basis_a) != to_default(basis_b)  # the two checks differ where the page shows them
        assert cell.startswith(to_default(basis_b)), (cell, to_default(basis_a), to_default(basis_b))
        wait(lambda: len(held) == 1, "basis B's edited request")  # sent once A's image is painted
        hold["edited"] = False
        release("edited")
        page.wait_for_function(IDLE, timeout=TIMEOUT_MS)
        trace = page.evaluate("() => S.trace")
        # every channel painted its responses in order of their requests, the last one B's
        for ch in ("maps", "edited"):
            seqs = [t[1] for t in trace if t[0] == ch and t[3]]
            assert seqs == sorted(seqs), (ch, trace)
        assert page.evaluate("() => S.shown.edited > S.shown.check - 2")
    finally:
        page.unroute("**/api/render")
        ctx.close()


def test_jnd_change_composed_in_the_page_in_chromium(app, browser, shots):
    """A JND slider's change is painted from the parts the server sent with the basis (no request while it moves):
    the composed pixels are the server's preview of the same settings within one 8-bit code, and on release the
    server's own preview follows and is painted after them."""
    ctx, page = _open(browser, app.server)
    try:
        page.wait_for_function("() => !channels.maps.busy && !channels.edited.busy", timeout=TIMEOUT_MS)
        res = page.evaluate("""async () => {
            await composeSettled(10000);
            if (!composeReady()) return { ready: false };
            S.edit.hemoglobin = 2.5; S.edit.melanin = -1.5; S.edit.shading = 0.5;
            const before = S.seq, ok = composeJnd(performance.now()), m = S.compose.meta;
            const px = canvasOf("edited").getContext("2d").getImageData(m.x, m.y, m.width, m.height).data;
            const h = unpack(await api("/api/render", { basis: S.basis, edit: editBody(S.edit), level: 0, views: ["edited"] }));
            const v = h.images.edited, e = v.img.data;
            let mx = 0;
            for (let i = 0; i < e.length; i++) { const d = Math.abs(e[i] - px[i]); if (d > mx) mx = d; }
            const A = S.composeA.codes;
            return { ready: true, ok, mx, n: e.length, same: [v.meta.x, v.meta.y, v.meta.width, v.meta.height].join() === [m.x, m.y, m.width, m.height].join(),
                     seq: S.shown.edited > before, a: A.length };
        }""")
        assert res["ready"] and res["ok"], res
        assert res["same"] and res["n"] > 0 and res["a"] * 4 == res["n"] * 3
        assert res["mx"] <= 1, res  # within one code of the server's preview
        assert res["seq"]
        # the slider, as a person moves it: composed while it moves (no render request), the server's on release
        page.wait_for_function("() => !channels.edited.busy && !channels.edited.next", timeout=TIMEOUT_MS)
        renders: list[int] = []
        page.on("request", lambda r: renders.append(1) if r.url.endswith("/api/render") else None)
        n0 = page.evaluate("() => S.trace.length")
        page.evaluate("""() => { const el = $("hemoglobin"); el.value = "1.2"; el.dispatchEvent(new Event("input"));
                                  el.value = "1.4"; el.dispatchEvent(new Event("input")); }""")
        page.wait_for_function("(n) => S.trace.slice(n).filter(t => t[0] === 'composed').length === 2", arg=n0,
                               timeout=TIMEOUT_MS)
        assert renders == []
        page.evaluate("""() => { const el = $("hemoglobin"); el.value = "1.6"; el.dispatchEvent(new Event("change")); }""")
        page.wait_for_function("(n) => S.trace.slice(n).some(t => t[0] === 'edited' && t[3])", arg=n0, timeout=TIMEOUT_MS)
        trace = page.evaluate("(n) => S.trace.slice(n)", n0)
        assert [t[0] for t in trace] == ["composed", "composed", "composed", "edited"], trace
        assert trace[-1][1] > trace[-2][1] and renders == [1]
        _shot(page, shots, "12-jnd-composed.png")
    finally:
        ctx.close()


def test_maps_made_in_the_page_are_the_servers_in_chromium(app, browser):
    """A basis change's maps are painted by the page from the level-0 densities (before any response): their pixels
    are the server's maps of that basis within one code (the same float64 sums in another order), their 1-99 % ranges,
    means and sds the server's to 1e-9."""
    ctx, page = _open(browser, app.server)
    try:
        page.wait_for_function("() => !channels.maps.busy && !channels.edited.busy && S.dens", timeout=TIMEOUT_MS)
        page.locator("#scatter").focus()
        page.keyboard.press("m")
        n0 = page.evaluate("() => S.trace.length")
        page.keyboard.press("ArrowLeft")  # a nudge of b_M: the maps made here at once
        page.wait_for_function("(n) => S.trace.slice(n).some(t => t[0] === 'maps' && t[3])", arg=n0, timeout=TIMEOUT_MS)
        kinds = page.evaluate("(n) => S.trace.slice(n).map(t => t[0])", n0)
        assert kinds.index("maps_local") < kinds.index("maps"), kinds
        res = page.evaluate("""async () => {
            const views = ["melanin", "hemoglobin", "shading"], m = S.dens.meta;
            const h = unpack(await api("/api/render", { basis: S.basis, edit: editBody(S.edit), level: 0, map_level: 0, views }));
            const mine = S.latency.filter(l => l.ch === "maps_local").length;
            const out = { diff: {}, meta: {}, ranges: h.ranges, stats: h.stats, local: mine };
            for (const k of views) {
              const px = canvasOf(k).getContext("2d").getImageData(m.x, m.y, m.width, m.height).data, e = h.images[k].img.data;
              let mx = 0, n = 0; for (let i = 0; i < e.length; i++) { const d = Math.abs(e[i] - px[i]); if (d > mx) mx = d; if (d) n++; }
              out.diff[k] = [mx, n, e.length];
              const v = h.images[k].meta; out.meta[k] = [v.x, v.y, v.width, v.height].join() === [m.x, m.y, m.width, m.height].join();
            }
            // the page's own numbers for the same basis
            S.paintWaiters.maps_local.push((r) => { window.__mine = r; });
            localMaps(performance.now());
            await new Promise((r) => { const f = () => (window.__mine ? r() : setTimeout(f, 5)); f(); });
            out.mine = { ranges: window.__mine.ranges, stats: window.__mine.stats };
            return out;
        }""")
        for k in ("melanin", "hemoglobin", "shading"):
            assert res["meta"][k], res["meta"]
            mx, _n, size = res["diff"][k]
            assert size > 0 and mx <= 1, (k, res["diff"][k])
            assert res["mine"]["ranges"][k] == pytest.approx(res["ranges"][k], rel=1e-9, abs=1e-12)
            for s in ("mean", "std"):
                assert res["mine"]["stats"][k][s] == pytest.approx(res["stats"][k][s], rel=1e-9, abs=1e-12)
        assert res["local"] >= 2
    finally:
        ctx.close()
