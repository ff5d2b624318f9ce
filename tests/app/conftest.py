"""The app's server on the shipped astronaut portrait, in a thread, and a small HTTP client for it."""

from __future__ import annotations

import http.client
import json
import threading
from types import SimpleNamespace

import pytest

from labrig.ui import photos


class Client:
    def __init__(self, port: int, token: str) -> None:
        self.port, self.token = port, token

    def request(self, method: str, path: str, body: bytes | None = None, *, token: bool = True,
                headers: dict | None = None) -> tuple[int, bytes, str]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=120)
        h = {"Content-Type": "application/json"}
        if token:
            h["X-Labrig-Token"] = self.token
        h.update(headers or {})
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        data = r.read()
        conn.close()
        return r.status, data, r.getheader("Content-Type") or ""

    def get_json(self, path: str) -> tuple[int, dict]:
        code, data, _ = self.request("GET", path)
        return code, json.loads(data)

    def post(self, path: str, obj) -> tuple[int, bytes]:
        code, data, _ = self.request("POST", path, json.dumps(obj).encode())
        return code, data


@pytest.fixture(scope="package")
def astronaut():
    path = photos.photo_path("astronaut")
    if path is None:
        pytest.skip("scikit-image (which ships the astronaut portrait) is not installed")
    return path


@pytest.fixture(scope="package")
def app(astronaut, tmp_path_factory):
    from labrig.ui.app.server import AppServer, make_server
    from labrig.ui.app.state import AppState

    out = tmp_path_factory.mktemp("app-out")
    state = AppState(astronaut, source_psf=photos.SOURCE_PSF, pixel_mm=photos.PIXEL_MM, log=lambda *a: None)
    server = AppServer(state, out_dir=str(out))
    srv = make_server(server, 0)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield SimpleNamespace(state=state, server=server, client=Client(server.port, server.token), out=out,
                          path=astronaut)
    srv.shutdown()
    srv.server_close()
