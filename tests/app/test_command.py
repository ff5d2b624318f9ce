"""``labrig app`` as a person runs it: the command prints the URL (127.0.0.1, a token), serves the page through
Starlette on uvicorn until Ctrl+C, and stops cleanly; the server's own refusals (no such route or method, a body
too large, the security headers, the per-port cookie); no hand-written HTTP is left."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request

SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)


def test_labrig_app_prints_its_url_serves_and_stops_on_ctrl_c(skin_session, tmp_path):
    cmd = [sys.executable, "-m", "labrig", "app", str(skin_session), "--no-browser", "--source-psf", SKIN1,
           "--out-dir", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        url = None
        t0 = time.monotonic()
        while url is None and time.monotonic() - t0 < 120:
            line = proc.stdout.readline()
            if not line:
                break
            m = re.match(r"labrig app: (http://127\.0\.0\.1:\d+/\?token=[\w-]{20,})$", line.strip())
            url = m.group(1) if m else None
        assert url is not None, proc.stderr.read() if proc.poll() is not None else "no URL printed"
        base, token = url.split("/?token=")
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"app.js" in r.read()
            cookie = r.headers["Set-Cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
        req = urllib.request.Request(base + "/api/info", headers={"X-Labrig-Token": token})
        with urllib.request.urlopen(req, timeout=30) as r:
            info = json.load(r)
        assert info["input_kind"] == "session" and info["saved"] is None
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "Traceback" not in err


def test_routes_methods_sizes_and_headers(app):
    c = app.client
    code, data, ctype = c.request("GET", "/api/render")
    assert code == 405 and ctype == "application/json" and "does not take GET" in json.loads(data)["error"]
    code, data, ctype = c.request("GET", "/nothing/here")
    assert code == 404 and ctype == "application/json" and "no such page" in json.loads(data)["error"]
    code, data, _ = c.request("GET", "/static/..%2Fstate.py")
    assert code == 404
    code, data, _ = c.request("POST", "/api/check", b"{" + b" " * (1 << 20) + b"}")
    assert code == 400 and "larger than" in json.loads(data)["error"]
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", app.server.port, timeout=30)
    conn.request("GET", f"/?token={app.server.token}")
    r = conn.getresponse()
    r.read()
    assert r.status == 200
    assert r.getheader("Content-Security-Policy").startswith("default-src 'self'")
    assert r.getheader("X-Content-Type-Options") == "nosniff" and r.getheader("Cache-Control") == "no-store"
    from labrig.ui.app.server import cookie_name

    assert r.getheader("Set-Cookie").startswith(f"{cookie_name(app.server)}={app.server.token};")
    assert r.getheader("Server") is None  # uvicorn's banner is off
    conn.close()
    # the token's cookie of this port opens the API; a wrong one does not
    code, _, _ = c.request("GET", "/api/info", token=False,
                           headers={"Cookie": f"{cookie_name(app.server)}={app.server.token}"})
    assert code == 200
    code, _, _ = c.request("GET", "/api/info", token=False, headers={"Cookie": f"{cookie_name(app.server)}=nope"})
    assert code == 403


def test_no_hand_written_http_is_left():
    import importlib.resources

    src = importlib.resources.files("labrig.ui.app").joinpath("server.py").read_text(encoding="utf-8")
    for gone in ("http.server", "BaseHTTPRequestHandler", "send_response", "rfile", "wfile"):
        assert gone not in src, gone
    assert "starlette" in src and "uvicorn" in src


def test_a_port_in_use_is_a_clear_error(app):
    import pytest

    from labrig.errors import ConfigError
    from labrig.ui.app.server import AppServer, make_server

    other = AppServer(app.state, out_dir=str(app.out))
    with pytest.raises(ConfigError, match="cannot listen on 127.0.0.1"):
        make_server(other, app.server.port)  # the package's server holds it
