"""``labrig translucency INPUT -o OUTPUT``: change the translucency of skin in an image.

INPUT is an image file (linear 16-bit TIFF/PNG, or 8-bit sRGB, linearized on the way in and re-encoded the
same way on the way out) or a session archive ``SESSION.h5`` holding a PP/PS polarization pair. The PSFs:

``--source-psf SPEC`` / ``--target-psf SPEC``
    ``model:name=R,G,B:...`` inline (e.g. ``dipole:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01``, 1/mm), a JSON
    file of model parameters (``{"model": ..., "settings": ..., "params": {...}}``), or ``SESSION.h5:SAMPLE``
    (a PSF fit stored in a session).
``--scale K``
    The target is the source with every length (the diffuse mean free path) multiplied by K.

Without ``--source-psf`` the source PSF is estimated blindly from the image (``labrig.analysis.blind``) and
printed in the inline form, so it can be reused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from labrig.argtypes import float_in, parse_region
from labrig.errors import ConfigError, InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("translucency", help="change skin translucency in an image by changing its PSF",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="INPUT", help="image file (.tif/.png/.jpg) or SESSION.h5 with a PP/PS pair")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT", help="output image (.tif/.png/.jpg)")
    p.add_argument("--source-psf", metavar="SPEC", help="PSF of the skin in INPUT (omit: blind estimate)")
    tg = p.add_mutually_exclusive_group(required=True)
    tg.add_argument("--target-psf", metavar="SPEC", help="PSF the skin should have")
    tg.add_argument("--scale", type=float, metavar="K", help="target = source with lengths multiplied by K")
    p.add_argument("--pixel-mm", type=float, metavar="P", help="pixel pitch on the skin, mm (else from the file)")
    p.add_argument("--components", metavar="DIR", help="also write the components as 16-bit TIFFs into DIR")
    p.add_argument("--method", choices=("components", "plain"), default="components",
                   help="component-aware (shading and hemoglobin changed, melanin kept) or plain per-channel "
                        "[components]")
    p.add_argument("--basis", default="ica", metavar="ica|default|session[:N]|FILE",
                   help="pigment basis: estimated by ICA on the skin (used when physical and well determined, "
                        "else the default), the default Chiba-group vectors, the basis labrig app saved last in "
                        "the SESSION.h5 input (session; session:N its save number N), or a JSON file "
                        '{"melanin": [R, G, B], "hemoglobin": [R, G, B]} [ica]')
    p.add_argument("--mask", default="auto", metavar="auto|all|FILE",
                   help="where to edit: the skin map (auto; faces found with OpenCV seed a skin colour model), "
                        "the whole frame (all: the image is all skin, e.g. a close-up), or an image FILE of the "
                        "input's size whose grey level is the skin weight (0 = leave alone) [auto]")
    p.add_argument("--region", metavar="R0,R1,C0,C1|FILE",
                   help="rows R0..R1 and columns C0..C1 (pixels) on which ICA estimates the basis, or a mask "
                        "image FILE of the input's size, white inside (labrig app's NAME.region.png) [search]")
    p.add_argument("--max-gain", type=float, default=None, metavar="G",
                   help="largest amplification of any spatial frequency when sharpening (>= 1; 'inf' for none) "
                        "[2: 6 dB]")
    p.add_argument("--noise", type=float, metavar="SIGMA",
                   help="relative noise of the image (density std); default: estimated from the image")
    p.add_argument("--blind-family", default="burley", choices=("burley", "gaussian"),
                   help="PSF family for the blind estimate [burley = normalized diffusion]")
    p.add_argument("--melanin", type=float, default=0.0, metavar="N", help="melanin edit, JND units [0]")
    p.add_argument("--hemoglobin", type=float, default=0.0, metavar="N", help="hemoglobin edit, JND units [0]")
    p.add_argument("--shading", type=float, default=0.0, metavar="N",
                   help="shading edit, JND units; positive darkens [0]")
    p.add_argument("--sample", metavar="NAME",
                   help="for a session holding pairs of several samples: the sample whose PP/PS pair(s) to edit")
    p.add_argument("--extinction", type=float_in(0.0, 0.5, "the analyzer's extinction ratio"), metavar="EPS",
                   help="analyzer extinction ratio for a session's PP/PS split [the session's calibration]")
    p.add_argument("--bits", type=int, choices=(8, 16), help="output bits per channel for PNG/TIFF (16: sRGB-encoded "
                   "if the input was, else linear) [the input's]")
    p.add_argument("--jpeg-quality", type=int, default=None, metavar="Q",
                   help="JPEG output quality 1..100 [95]")
    p.add_argument("--jpeg-subsampling", choices=("4:4:4", "4:2:2", "4:2:0"), default=None,
                   help="JPEG output chroma subsampling [4:2:0]")
    p.add_argument("--uncertainty", action="store_true",
                   help="also write the per-pixel standard deviation of the result from the source PSF's posterior "
                        "(--source-psf SESSION.h5:SAMPLE; with --components DIR, as uncertainty.tif): the delta "
                        "method through one extra edit per PSF parameter")
    p.add_argument("--overwrite", action="store_true",
                   help="replace OUTPUT (and the component files) if they exist; an input is never replaced")
    p.set_defaults(func=run)


COMPONENT_FILES = ("diffuse.tif", "hemoglobin.tif", "shading.tif", "melanin.tif", "skin.tif", "uncertainty.tif",
                   "scales.json")


def _psf_file(spec: str | None) -> str | None:
    """The file a PSF option reads (a JSON file, or the session of SESSION.h5:SAMPLE), if any."""
    if not spec:
        return None
    for ext in (".h5:", ".hdf5:"):
        if ext in spec:
            return spec.partition(ext)[0] + ext[:-1]
    return spec if os.path.isfile(spec) else None


def _check_files(args: argparse.Namespace) -> None:
    """Every output checked against every input before the work starts (labrig.outputs)."""
    from labrig.outputs import check_outputs

    extra = [f for f in (args.mask, args.basis) if f not in ("auto", "all", "ica", "default", "session")
             and not f.startswith("session:")]
    if args.region and "," not in args.region:
        extra.append(args.region)  # a mask image
    inputs = [i for i in (args.input, _psf_file(args.source_psf), _psf_file(args.target_psf), *extra) if i]
    check_outputs([(args.output, "-o")], inputs, overwrite=args.overwrite)
    if args.components:
        if os.path.exists(args.components) and not os.path.isdir(args.components):
            raise ConfigError(f"{args.components} exists and is not a folder", source="--components")
        check_outputs([(os.path.join(args.components, f), "--components") for f in COMPONENT_FILES], inputs,
                      overwrite=args.overwrite, need_folder=False)


def _resolve_spec(text: str, option: str):
    from labrig.analysis.translucency import PSFSpec, parse_psf_spec

    if text.lower().endswith(".json") or os.path.isfile(text):
        try:
            with open(text, encoding="utf-8") as fh:
                data = json.load(fh)
        except OSError as err:
            raise ConfigError(f"cannot read {text}: {err.strerror}", source=option) from None
        except json.JSONDecodeError as err:
            raise ConfigError(f"{text} is not valid JSON: {err.msg}", source=option, line=err.lineno) from None
        try:
            return PSFSpec.from_mapping(data)
        except InputError as err:
            raise ConfigError(f"{text}: {err}", source=option) from None
    if ".h5:" in text or ".hdf5:" in text:
        return _spec_from_session(text, option)
    try:
        return parse_psf_spec(text)
    except InputError as err:
        raise ConfigError(f"{err}; write e.g. dipole:mua=0.03,0.17,0.48:musp=0.74,0.88,1.01", source=option) from None


def _spec_from_session(text: str, option: str):
    """``SESSION.h5:SAMPLE[:MODEL]`` -> the PSF that ``labrig fit-psf`` fitted for that sample (posterior
    medians; labrig.psf_archive.fitted_spec), as a PSFSpec."""
    from labrig.errors import ArchiveError
    from labrig.psf_archive import fitted_spec
    from labrig.session import open_session

    path, _, rest = text.partition(".h5:") if ".h5:" in text else text.partition(".hdf5:")
    path += ".h5" if ".h5:" in text else ".hdf5"
    sample, _, model = rest.partition(":")
    if not os.path.isfile(path):
        raise ConfigError(f"no session file {path}", source=option)
    with open_session(path, "r") as session:
        try:
            spec, model, caps = fitted_spec(session, sample, model or None)
        except ArchiveError as err:
            raise ConfigError(f"{path}: {err}", source=option) from None
    print(f"{option}: {model} fit of {', '.join(caps)} (sample {sample})")
    return spec


def _posterior_covariances(text: str):
    """``SESSION.h5:SAMPLE[:MODEL]`` -> per channel the covariance of the log PSF parameters of the fit that
    --source-psf reads (labrig.psf_archive.posterior_covariances), for --uncertainty."""
    from labrig.errors import ArchiveError
    from labrig.psf_archive import fitted_spec, posterior_covariances
    from labrig.session import open_session

    path, _, rest = text.partition(".h5:") if ".h5:" in text else text.partition(".hdf5:")
    path += ".h5" if ".h5:" in text else ".hdf5"
    sample, _, model = rest.partition(":")
    with open_session(path, "r") as session:
        _spec, model, _caps = fitted_spec(session, sample, model or None)
        try:
            return posterior_covariances(session, sample, model)
        except ArchiveError as err:
            raise ConfigError(f"{path}: {err}", source="--uncertainty") from None


def _load_session(path: str, extinction: float | None, centred: bool = False, sample: str | None = None):
    """PP/PS pairs of a session -> (diffuse, specular) normalized by the white reference's diffuse, pixel_mm,
    mask of usable pixels (see :func:`labrig.pipeline.pair_images`; repeats are averaged), and with
    ``centred`` the same pairs with Bayer R and B centred on their tiles (PairImages, for the basis
    estimate; else None), and the diffuse's sensor noise from the session's camera calibration
    (:class:`labrig.analysis.photo_noise.SensorNoise`, or None without one)."""

    import numpy as np

    from labrig.errors import ArchiveError
    from labrig.pipeline import pair_images
    from labrig.session import open_session

    with open_session(path, "r") as session:
        from labrig.ui.commands.hemoglobin_ref import unpressed_pairs

        pairs, pressed = unpressed_pairs(session, sample)
        if pressed:  # the skin under a glass slide (pressure blanching) is not the sample's image
            print(f"session {path}: {len(pressed)} pressed pair(s) left out ({', '.join(c.name for c in pressed)}: "
                  "pressure blanching, for labrig hemoglobin-reference)")
        if not pairs:
            held = sorted({c.sample for c in session.captures(kind="pair")} - {None})
            raise ArchiveError("the session holds no PP/PS pair (captures of kind 'pair')"
                               + (f" of sample {sample!r}; it holds pairs of {', '.join(held)}" if sample and held
                                  else ""), path=path)
        samples = sorted({c.sample for c in pairs}, key=str)
        if len(samples) > 1:
            # Pairs of different samples are different images: averaging them makes a picture of nothing.
            raise ConfigError(f"{path} holds PP/PS pairs of {len(samples)} samples ({', '.join(map(str, samples))}); "
                              "choose one with --sample NAME", source="--sample")
        if not session.captures(kind="white"):
            raise ArchiveError("the session holds no white reference (kind 'white') to normalize by", path=path)
        # the caller's extinction, when given, instead of the session's calibration
        view = session if extinction is None else _WithExtinction(session, float(extinction))
        img = pair_images(view, pairs, variance=True)
        img_c = pair_images(view, pairs, centre=True) if centred else None
    n_bad = int(np.count_nonzero(~img.valid))
    print(f"session {path}: {len(pairs)} PP/PS pair(s) of sample {pairs[0].sample}, extinction {img.extinction:g}, {img.pixel_mm:g} mm/px "
          f"(2x2 binned); {n_bad} saturated or unreferenced pixel(s) left unchanged")
    sensor = None
    if img.diffuse_var is not None:
        from labrig.analysis.photo_noise import SensorNoise

        sensor = SensorNoise(img.diffuse_var, str(img.noise_source))
    return img.diffuse, img.specular, img.pixel_mm, (None if n_bad == 0 else img.valid), img_c, sensor


class _WithExtinction:
    """A read-only session view whose polarizer calibration carries a given extinction ratio."""

    def __init__(self, session, extinction: float) -> None:
        self._s, self._eps = session, extinction

    def calibration(self, name: str):
        cal = self._s.calibration(name)
        return {**(cal or {}), "extinction": self._eps} if name == "polarizer" else cal

    def __getattr__(self, name: str):
        return getattr(self._s, name)


def load_input(path: str, extinction: float | None = None, centred: bool = False, sample: str | None = None):
    """-> (diffuse, specular or None, encoding, pixel_mm or None, mask of usable pixels or None, centred pairs or
    None, the decoded Image or None for a session, a session's sensor noise from its camera calibration or None)."""
    from labrig.imageio import read_image

    if path.lower().endswith((".h5", ".hdf5")):
        diffuse, specular, pixel_mm, usable, img_c, sensor = _load_session(path, extinction, centred, sample)
        return diffuse, specular, "linear16", pixel_mm, usable, img_c, None, sensor
    img = read_image(path)
    if img.orientation != 1:
        print(f"{path}: EXIF orientation {img.orientation} applied")
    if img.profile is not None and not img.profile.lower().startswith("srgb"):
        print(f"{path}: colour profile {img.profile!r} converted to linear sRGB"
              + (f"; {img.n_out_of_gamut} pixel(s) lie outside sRGB" if img.n_out_of_gamut else ""))
    return img.rgb, None, img.encoding, img.pixel_mm, None, None, img, None


def _separate(diffuse, basis, centred=None, region=None):
    """Pigment separation: labrig.analysis.separation's ICA (automatic region search), or the default basis.

    ``centred``: the same image with Bayer R and B centred on their tiles (PairImages), on which the basis
    is estimated (channels compared at one point); the maps are then computed on ``diffuse``.
    Returns (separation, mask of pixels with a usable density or None when all are usable)."""
    import numpy as np

    from labrig.analysis.basis import choose_basis, default_basis
    from labrig.analysis.translucency import separate_with_basis

    if isinstance(basis, tuple):
        bm, bh = (np.asarray(v, dtype=np.float64) for v in basis)
        print(f"separation: given basis (--basis FILE) b_M={tuple(np.round(bm / np.linalg.norm(bm), 4))}, "
              f"b_H={tuple(np.round(bh / np.linalg.norm(bh), 4))}")
        B = np.column_stack([bm / np.linalg.norm(bm), bh / np.linalg.norm(bh), np.ones(3)])
        return separate_with_basis(diffuse, B), None
    if basis != "ica":
        choice = default_basis("--basis default")
        print(f"separation: {choice.describe()}")
        return separate_with_basis(diffuse), None
    from labrig.analysis import density, separation

    d, valid, _rep = density.density(diffuse, np.ones(3))
    est, failure = None, None
    try:
        if centred is not None:
            d_c, valid_c, _ = density.density(centred.diffuse, np.ones(3), mask=centred.valid)
            est = separation.separate(d_c, mask=valid_c, rng=0, noise_filters=centred.noise_filters, region=region)
        else:
            est = separation.separate(d, mask=valid, rng=0, region=region)
    except InputError as err:
        failure = str(err)
    if est is not None:
        bm, bh = est.B[:, 0], est.B[:, 1]
        print(f"separation: ICA estimate b_M=({bm[0]:.4f},{bm[1]:.4f},{bm[2]:.4f}), "
              f"b_H=({bh[0]:.4f},{bh[1]:.4f},{bh[2]:.4f}), score {est.score:.3g} deg, region {est.region}")
    choice = choose_basis(est, failure=failure)
    print(f"separation: {choice.describe()}")
    if choice.source == "ica":
        sep = est if centred is None else separation.separate(d, mask=valid, basis=(bm, bh))
        return sep, (None if bool(np.all(valid)) else valid)
    return separate_with_basis(diffuse), None


def _read_mask(path: str, shape: tuple[int, int]):
    """A mask file -> skin weight (H, W) in [0, 1]: grey level / full scale (colour files: their mean)."""
    import numpy as np

    from labrig.imageio import read_image

    img = read_image(path, encoding="linear")
    m = np.asarray(img.rgb, dtype=np.float64).mean(axis=2)
    if m.shape != tuple(shape):
        raise ConfigError(f"{path}: the mask is {m.shape[1]}x{m.shape[0]} px, the input {shape[1]}x{shape[0]}; give "
                          "a mask of the input's size", source="--mask")
    return np.clip(m, 0.0, 1.0)


def _read_basis(path: str):
    """A basis file {"melanin": [R, G, B], "hemoglobin": [R, G, B]} -> (b_M, b_H)."""
    import math

    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except OSError as err:
        raise ConfigError(f"cannot read {path}: {err.strerror}", source="--basis") from None
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path} is not valid JSON: {err.msg}", source="--basis", line=err.lineno) from None
    vecs = []
    for key in ("melanin", "hemoglobin"):
        v = data.get(key) if isinstance(data, dict) else None
        if not (isinstance(v, list) and len(v) == 3 and all(isinstance(a, (int, float)) and math.isfinite(a)
                                                            for a in v) and any(a != 0 for a in v)):
            raise ConfigError(f'{path}: "{key}" must be three finite numbers (R, G, B), not all 0; write e.g. '
                              '{"melanin": [0.41, 0.36, 0.84], "hemoglobin": [0.30, 0.68, 0.67]}', source="--basis")
        vecs.append(tuple(float(a) for a in v))
    return vecs[0], vecs[1]


def _max_gain(value: float | None) -> float:
    from labrig.analysis.skin_edit import MAX_GAIN

    g = MAX_GAIN if value is None else float(value)
    if not g >= 1.0:  # NaN fails too
        raise ConfigError(f"--max-gain must be >= 1 (1: no sharpening; inf: no cap), got {value}", source="--max-gain")
    return g


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from labrig.analysis import blind
    from labrig.analysis.translucency import Edits
    from labrig.imageio import write_image

    if args.pixel_mm is not None and not (1e-4 <= args.pixel_mm <= 10):
        raise ConfigError(f"--pixel-mm must be the pixel pitch on the skin, within 0.0001..10 mm, got "
                          f"{args.pixel_mm}", source="--pixel-mm")
    if args.scale is not None and not (1e-3 <= args.scale <= 1e3):
        raise ConfigError(f"--scale must be a factor on the skin's lengths within 0.001..1000, got {args.scale}",
                          source="--scale")
    max_gain = _max_gain(args.max_gain)
    if args.uncertainty and not (args.source_psf and (".h5:" in args.source_psf or ".hdf5:" in args.source_psf)):
        raise ConfigError("--uncertainty needs the source PSF's posterior: give --source-psf SESSION.h5:SAMPLE (a "
                          "PSF that labrig fit-psf fitted)", source="--uncertainty")
    jpeg_out = args.output.lower().endswith((".jpg", ".jpeg"))
    if args.jpeg_quality is not None and not 1 <= args.jpeg_quality <= 100:
        raise ConfigError(f"--jpeg-quality must be within 1..100, got {args.jpeg_quality}", source="--jpeg-quality")
    for opt, val in (("--jpeg-quality", args.jpeg_quality), ("--jpeg-subsampling", args.jpeg_subsampling)):
        if val is not None and not jpeg_out:
            raise ConfigError(f"{opt} applies to JPEG output; {args.output} is not .jpg", source=opt)
    if args.bits is not None and jpeg_out:
        raise ConfigError("--bits applies to PNG/TIFF output; JPEG holds 8 bits", source="--bits")
    if args.basis == "session" or args.basis.startswith("session:"):  # saved by labrig app (labrig.ui.app.saving)
        from labrig.ui.app.saving import session_basis

        number = args.basis.partition(":")[2]
        if args.basis != "session" and not number.isdigit():
            raise ConfigError(f"--basis session:N takes a save number N (1, 2, ...), got {args.basis!r}",
                              source="--basis")
        bm_s, bh_s, saved = session_basis(args.input, args.sample, int(number) if number else None)
        print(f"basis: saved by labrig app at {saved.get('saved')} in {saved.get('analysis')} "
              f"({saved.get('basis_source')}" + (f", region {saved['region']}" if saved.get("region") else "") + ")")
        basis_arg = (bm_s, bh_s)
    else:
        basis_arg = args.basis if args.basis in ("ica", "default") else _read_basis(args.basis)
    _check_files(args)
    whole = args.mask == "all"
    ica = args.method == "components" and args.basis == "ica"
    diffuse, specular, encoding, file_pixel, usable, centred, img, sensor = load_input(args.input, args.extinction, ica,
                                                                                       args.sample)
    pixel_mm = args.pixel_mm if args.pixel_mm is not None else file_pixel
    if pixel_mm is None or not pixel_mm > 0:
        from labrig.faces import scale_hint

        raise ConfigError("the image carries no pixel scale; give --pixel-mm P (mm per pixel on the skin)"
                          + scale_hint(diffuse), source="--pixel-mm")
    region = parse_region(args.region, diffuse.shape[:2])

    if args.source_psf:
        source = _resolve_spec(args.source_psf, "--source-psf")
    else:
        est = blind.estimate_psf(diffuse, pixel_mm, family=args.blind_family)
        source = est.spec()
        print("blind PSF estimate (Carasso APEX-style spectral fit):")
        print("  " + est.summary().replace("\n", "\n  "))
        print(f"  --source-psf {source.to_text()}")
    target = source.scaled(args.scale) if args.scale is not None else _resolve_spec(args.target_psf,
                                                                                    "--target-psf")
    edits = Edits(melanin=args.melanin, hemoglobin=args.hemoglobin, shading=args.shading)
    if args.method != "components" and not edits.is_zero():
        raise ConfigError("component edits need --method components", source="--melanin")
    if whole and args.uncertainty:
        raise ConfigError("--uncertainty works on the skin edit (--mask auto or FILE), not --mask all",
                          source="--uncertainty")
    if whole:
        image, comps, info = _edit_frame(args, diffuse, specular, usable, centred, source, target, pixel_mm, edits,
                                         basis_arg, region, max_gain, sensor)
    else:
        image, comps, info = _edit_skin(args, diffuse, specular, encoding, usable, source, target, pixel_mm, edits,
                                        basis_arg, region, max_gain, img, centred, sensor)
    enc = encoding if encoding in ("linear16", "srgb8", "srgb16") else "linear16"
    jpeg = args.output.lower().endswith((".jpg", ".jpeg"))
    if jpeg:
        enc = "srgb8"
    if args.bits is not None and not jpeg:
        enc = {8: "srgb8", 16: "srgb16" if enc.startswith("srgb") else "linear16"}[args.bits]
    rep = write_image(args.output, image, encoding=enc, pixel_mm=pixel_mm, bits=args.bits,
                      jpeg_quality=args.jpeg_quality if jpeg else None,
                      jpeg_subsampling=args.jpeg_subsampling if jpeg else None,
                      metadata=None if img is None else img.metadata)
    print(f"source: {source.to_text()}")
    print(f"target: {target.to_text()}")
    for line in info:
        print(line)
    print(f"wrote {rep.path} ({enc})")
    if rep.n_below_zero or rep.n_above_one:
        print(f"note: clipped {rep.n_below_zero} pixel(s) below 0 and {rep.n_above_one} above full scale",
              file=sys.stderr)
    if args.components:
        os.makedirs(args.components, exist_ok=True)
        scales = {}
        for name, arr in comps.items():
            # 16-bit linear files hold [0, 1]: a component that exceeds 1 is divided by its maximum, and the
            # factor is written to scales.json (value = file value * scale).
            top = float(np.max(arr))
            scales[name] = top if top > 1.0 else 1.0
            r = write_image(os.path.join(args.components, f"{name}.tif"), arr / scales[name], encoding="linear16",
                            pixel_mm=pixel_mm)
            print(f"wrote {r.path}" + (f" (clipped {r.n_below_zero} px below 0)" if r.n_below_zero else ""))
        with open(os.path.join(args.components, "scales.json"), "w", encoding="utf-8") as fh:
            json.dump(scales, fh, indent=1)
    return 0


def _edit_skin(args, diffuse, specular, encoding, usable, source, target, pixel_mm, edits, basis, region, max_gain,
               img=None, centred=None, sensor=None):
    """The default: only the skin, through labrig.retouch (the path the demo and the app take)."""
    import numpy as np

    from labrig.retouch import prepare, retouch

    mask = None if args.mask == "auto" else _read_mask(args.mask, diffuse.shape[:2])
    # A session's diffuse is divided by its white reference already: its white is 1, not an estimate. Its
    # basis comes from the centred superpixels (labrig.retouch.centred_basis), on the skin the map finds.
    session_ica = centred is not None and basis == "ica"
    prep = prepare(diffuse, encoding, method=args.method, basis="default" if session_ica else basis, mask=mask,
                   usable=usable, region=region, pixel_mm=pixel_mm,
                   chroma_subsampling=None if img is None else img.chroma_subsampling,
                   jpeg=None if img is None else img.jpeg,
                   white=np.ones(3) if img is None else None, sensor=sensor)
    if session_ica:
        import dataclasses

        from labrig.retouch import centred_basis

        choice, est = centred_basis(centred, prep.skin.weight, region=region)
        if est is not None:
            print(f"ICA estimate on the skin's centred superpixels: score {est.score:.3g} deg")
        prep = dataclasses.replace(prep, basis=choice)
    for line in prep.describe():
        print(line)
    res = retouch(prep, source, target, pixel_mm, edits=edits, max_gain=max_gain,
                  noise=args.noise)
    sd = None
    if args.uncertainty:
        from labrig.analysis.edit_uncertainty import result_sd

        covs = _posterior_covariances(args.source_psf)
        fixed = None if args.scale is not None else target

        def target_of(s):
            return s.scaled(args.scale) if fixed is None else fixed

        sd, _ = result_sd(lambda s, t: retouch(prep, s, t, pixel_mm, edits=edits, max_gain=max_gain,
                                               noise=args.noise).image, source, covs, target_of)
    image = res.image if specular is None else res.image + np.asarray(specular).reshape(
        diffuse.shape[:2] + (-1,))
    rep = res.report
    info = [f"method: {res.change.method} on the skin's box rows {res.box[0]}..{res.box[1]}, columns "
            f"{res.box[2]}..{res.box[3]}; {rep['n_new_above_one']} pixel(s) newly above full scale, "
            f"{rep['n_new_below_zero']} below 0",
            "delivered: " + ", ".join(f"{ch} {'all frequencies' if f is None else f'up to {f:.3g} cycles/mm'}"
                                      for ch, f in zip("RGB", rep["delivered_to"], strict=True))]
    comps = {"diffuse": res.image, "skin": np.repeat(prep.skin.weight[..., None], 3, axis=2).astype(np.float64)}
    if sd is not None:
        comps["uncertainty"] = sd
        on = prep.skin.weight > 0
        rel = sd[on] / np.maximum(np.abs(res.image[on]), 1e-12)
        info.append(f"uncertainty (from the source PSF's posterior): median {np.median(rel):.2g}, 95th percentile "
                    f"{np.percentile(rel, 95):.2g} of the value on the skin (R, G, B together)")
    if prep.basis is not None:
        r0, r1, c0, c1 = res.box

        def full(name):  # the box's map in a frame of zeros (transmittance 1 outside the box)
            a = np.zeros(diffuse.shape[:2])
            a[r0:r1, c0:c1] = res.components[name]
            return a

        comps["melanin"] = np.exp(-full("melanin")[..., None] * prep.basis.melanin)
        comps["hemoglobin"] = np.exp(-full("hemoglobin")[..., None] * prep.basis.hemoglobin)
        comps["shading"] = np.repeat(np.exp(-full("shading"))[..., None], 3, axis=2)
    return image, comps, info


def _edit_frame(args, diffuse, specular, usable, centred, source, target, pixel_mm, edits, basis, region, max_gain,
                sensor=None):
    """``--mask all``: the whole frame is skin (a close-up, the simulated face). It regularizes with one white
    level per map (``--noise``, else each map's own estimate), not the sensor's noise model: it says so."""
    import numpy as np

    from labrig.analysis.skin_edit import capped_targets
    from labrig.analysis.translucency import change_translucency

    separation = None
    mask = None
    if args.method == "components":
        separation, mask = _separate(diffuse, basis, centred, region)
    if usable is not None:
        mask = usable if mask is None else (mask & usable)
    res = change_translucency(diffuse, specular, separation, source, capped_targets(source, target, max_gain),
                              pixel_mm, noise=args.noise, edits=edits, mask=mask)
    pads = sorted({f.radius_px for fl in res.filters.values() for f in fl if not f.skipped})
    info = [f"method: {res.method} on the whole frame; padding radius {pads or [0]} px; skipped channels: "
            f"{sum(f.skipped for fl in res.filters.values() for f in fl)}"]
    if args.noise is not None:
        info.append(f"noise model: one white level, --noise {args.noise:g}")
    else:
        info.append("noise model: one white level per map, estimated from the map itself (--mask all)"
                    + ("" if sensor is None else f"; {sensor.source} is not used on this path: --mask auto or a "
                       "mask FILE models the sensor's noise per pixel from it"))
    comps = {"diffuse": res.diffuse}
    if "hemoglobin" in res.components:
        comps["hemoglobin"] = res.components["hemoglobin"]
        comps["shading"] = res.components["shading"]
        b_m = separation.B[:, 0] if separation is not None else np.zeros(3)
        comps["melanin"] = np.exp(-res.components["melanin"][..., None] * b_m)
    return res.image, comps, info
