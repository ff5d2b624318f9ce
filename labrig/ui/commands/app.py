"""``labrig app [SESSION.h5 | IMAGE]``: the interactive step of Tsumura et al.'s method in a local web app.

The pigment basis by hand (handles on the plane orthogonal to (1, 1, 1), over the skin's densities), ICA re-run
on a drawn region, and the translucency edit with its preview; the export runs the same code as
``labrig translucency`` (:mod:`labrig.retouch`) and gives the same image for the same settings. Save keeps the
basis, region and edit: in a session's /analysis/app/<sample> (its writer lock taken for the write only; then
``labrig translucency SESSION.h5 --basis session`` uses it), or beside an image as STEM.app.basis.json and
STEM.app.json with the reproducing command; the app reopened on the input offers it. A hemoglobin direction
measured by pressure blanching is a third handle: the opened session's (when it holds the blanching captures of the
hemoglobin-reference protocol), or --hemoglobin-reference FILE's. See docs/app.md.
Without INPUT it opens the shipped public-domain portrait (scikit-image's astronaut) when installed, at the scale
its face implies (1.5 mm per pixel: the face box is 93 px wide).
"""

from __future__ import annotations

import argparse
import os
import sys

from labrig.argtypes import float_in, int_in


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("app", help="interactive pigment basis and translucency edit in a local web app",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", nargs="?", metavar="SESSION.h5|IMAGE",
                   help="image file or session with a PP/PS pair [the shipped astronaut portrait]")
    p.add_argument("--source-psf", metavar="SPEC", help="PSF of the skin in INPUT, as labrig translucency takes it "
                   "(omit: blind estimate; the shipped portrait: the README's example)")
    p.add_argument("--pixel-mm", type=float_in(1e-4, 10.0, "the pixel pitch on the skin, mm"), metavar="P",
                   help="pixel pitch on the skin, mm (else from the file)")
    p.add_argument("--extinction", type=float_in(0.0, 0.5, "the analyzer's extinction ratio"), metavar="EPS",
                   help="analyzer extinction for a session's PP/PS split")
    p.add_argument("--sample", metavar="NAME", help="for a session holding pairs of several samples: which one")
    p.add_argument("--hemoglobin-reference", metavar="FILE",
                   help="a third handle, the hemoglobin direction measured by pressure blanching: a basis JSON that "
                        "labrig hemoglobin-reference SESSION.h5 -o FILE wrote, or such a SESSION.h5 (measured) "
                        "[the opened session's blanching captures, when it has them]")
    p.add_argument("--out-dir", metavar="DIR", help="where exports and basis files go [the current folder]")
    p.add_argument("--host", default="127.0.0.1", help="address to bind [127.0.0.1; anything else is reachable "
                   "from other machines]")
    p.add_argument("--port", type=int_in(0, 65535, "a TCP port"), default=0, help="port [0: any free one]")
    p.add_argument("--no-browser", action="store_true", help="print the URL only; do not open a browser")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from labrig.errors import ConfigError

    try:  # the server's libraries: labrig's "app" extra
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"labrig app needs Starlette and uvicorn ({err.name} is missing): "
                          "pip install 'labrig[app]'", source="labrig app") from None
    from labrig.ui.app.saving import is_session
    from labrig.ui.app.server import AppServer, make_server, url_of
    from labrig.ui.app.state import AppState

    path, source, pixel = args.input, args.source_psf, args.pixel_mm
    if path is None:
        from labrig.ui.photos import PHOTOS, SOURCE_PSF, photo_path

        path = photo_path("astronaut")
        if path is None:
            raise ConfigError("give an IMAGE or SESSION.h5 (the shipped portrait needs scikit-image)", source="INPUT")
        source = source or SOURCE_PSF
        pixel = pixel or PHOTOS["astronaut"].pixel_mm  # its face's scale (93 px wide: 1.5 mm/px), not issue 16's 0.25
    if not os.path.isfile(path):
        raise ConfigError(f"no such file {path}", source="INPUT")
    out_dir = os.path.abspath(args.out_dir or os.getcwd())
    if not os.path.isdir(out_dir):
        raise ConfigError(f"{out_dir} is not a folder", source="--out-dir")
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: binding to {args.host}: anyone who can reach it and has the URL's token can use the app",
              file=sys.stderr)
    if args.hemoglobin_reference is not None and not os.path.isfile(args.hemoglobin_reference):
        raise ConfigError(f"no such file {args.hemoglobin_reference}", source="--hemoglobin-reference")
    print(f"preparing {path} (noise model, faces, skin map, ICA on the skin) ...")
    state = AppState(path, source_psf=source, pixel_mm=pixel, extinction=args.extinction,
                     sample=args.sample)
    for line in state.prep.describe():
        print(line)
    app = AppServer(state, out_dir=out_dir, host=args.host, hemoglobin_reference=args.hemoglobin_reference)
    if app.saved is not None and "error" not in app.saved:
        n_saves = len(app.saved.get("saves") or [])
        print(f"found a saved {app.saved.get('basis_source')} basis ({app.saved.get('saved')}, save "
              f"{app.saved.get('save', 1)} of {max(n_saves, 1)}); the page offers it and the earlier saves")
    elif app.saved is not None:
        print(app.saved["error"], file=sys.stderr)
    ref = app.reference
    if ref.record is not None:
        r = ref.record
        kept = " kept by the latest save" if ref.source == "saved" else ""
        print(f"hemoglobin reference{kept} ({ref.file}): handle ({r['handle'][0]:.4f}, {r['handle'][1]:.4f}), in-plane "
              f"angle {r['plane_angle_deg']:.2f} +- {r['plane_sigma_deg']:.2f} deg; the page shows it as a third handle")
    elif is_session(path):
        print(ref.reason)
    srv = make_server(app, args.port)
    url = url_of(app)
    print(f"labrig app: {url}")
    print(f"(Starlette on uvicorn, {args.host}:{app.port}; the token in the URL is needed on every request)")
    print("(Ctrl+C stops it)")
    sys.stdout.flush()
    if not args.no_browser:
        import webbrowser

        webbrowser.open(url)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.server_close()
    return 0
