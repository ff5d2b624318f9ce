"""The page in a real browser: Debian's headless ``chromium`` (skipped where it is not installed) loads the app,
paints every view, and runs the page's own latency script once, which moves b_M, a JND slider and the
translucency slider through the page's handlers and posts its timings back to the server."""

from __future__ import annotations

import math
import shutil
import subprocess

import pytest

CHROMIUM = shutil.which("chromium")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)")
def test_page_loads_paints_and_follows_changes(app, tmp_path):
    from labrig.ui.app.server import url_of

    before = len(app.server.bench_results)
    app.server.bench_event.clear()
    url = url_of(app.server) + "&bench=1"
    cmd = [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1400,900", "--virtual-time-budget=60000",
           "--dump-dom", url]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=240).stdout
    assert 'data-ready="1"' in dom, dom[-2000:]  # info, the fixed views, the maps and the edited preview came
    assert "user b_M" in dom and "ICA (latest run): score" in dom
    assert app.server.bench_event.wait(30)
    res = app.server.bench_results[before]
    for key in ("basis_maps", "basis_edited", "jnd", "scale_drag", "scale_release"):
        assert len(res[key]) == 1 and math.isfinite(res[key][0]) and res[key][0] > 0
    chk = res["checks"]
    assert chk["nudged"] and chk["undone"]  # an arrow key moved b_H, Ctrl+Z put it back
    assert chk["runs_after"] == chk["runs_before"] + 1  # the drawn rectangle re-ran ICA there
    # the rectangle's corners, from viewport pixels back to image rows and columns (to a pixel's rounding)
    assert all(abs(a - b) <= 1 for a, b in zip(chk["region"], chk["asked"], strict=True)), chk
    assert list(app.state.runs[-1].region) == chk["region"]
    # the page's request went through the API without the token in it: the cookie carried it
    code, _, _ = app.client.request("GET", "/api/info", token=False)
    assert code == 403
