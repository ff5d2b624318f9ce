"""The app's server on the shipped astronaut portrait, in a thread, a small HTTP client for it, and a small
synthetic session with one PP/PS pair (the session input, save and ``--basis session``)."""

from __future__ import annotations

import contextlib
import http.client
import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from _labrig_testing.sessions import pair_session
from scipy import ndimage

from labrig.analysis.translucency import B_DEFAULT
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


P = 0.05  # mm per pixel after 2x2 binning
SKIN1 = "dipole:n=1.4:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01"  # Jensen et al. 2001 Skin1 (docs/physics.md §5)


def _skin(shape, rng):
    """Diffuse skin of the density model (default basis) with smooth textured maps, relative to white."""
    def tex(s):
        return ndimage.gaussian_filter(rng.standard_normal(shape), s) * s
    c = np.stack([0.5 + 0.15 * tex(3), 0.4 + 0.10 * tex(3), 0.2 + 0.10 * tex(5)], axis=-1)
    return np.exp(-(c @ B_DEFAULT.T))


@pytest.fixture
def skin_session(tmp_path):
    """A 64 x 80 session (white reference and one PP/PS pair of sample "skin", a specular patch): its path."""
    dif = _skin((64, 80), np.random.default_rng(5))
    white = np.array([4.0e6, 3.5e6, 3.0e6])
    spec = np.zeros_like(dif)
    spec[10:20, 10:30] = 0.2
    path = tmp_path / "s.h5"
    pair_session(path, dif * white, spec * white, white)
    return path


@contextlib.contextmanager
def serving(server):
    """Serve an AppServer (labrig.ui.app.server) in a thread; yields a Client with its token."""
    from labrig.ui.app.server import make_server

    srv = make_server(server, 0)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        yield Client(server.port, server.token)
    finally:
        srv.shutdown()
        srv.server_close()
        th.join(10)


@pytest.fixture
def serve():
    return serving


@pytest.fixture
def own_runs(app):
    """The shared ``app``, with the runs a test adds to its region history taken out after it (other tests read
    the latest run: a painted one left behind would change what they save)."""
    kept = list(app.state.runs)
    yield app
    app.state.runs[:] = kept
