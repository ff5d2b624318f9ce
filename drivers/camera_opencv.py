"""Cameras through OpenCV ``VideoCapture`` (UVC webcams and the like), set up for radiometric work.

Backend. The rig file chooses OpenCV's capture backend with ``backend = "v4l2" | "dshow" | "msmf" |
"avfoundation" | "any"`` (``cv2.CAP_V4L2``, ``CAP_DSHOW``, ``CAP_MSMF``, ``CAP_AVFOUNDATION``, ``CAP_ANY``).
Without it: Linux v4l2, Windows msmf, macOS avfoundation, any other platform any. On Linux the backend is
named rather than left to CAP_ANY because OpenCV's registry may rank GStreamer above V4L2 for cameras
(``cv2.videoio_registry.getCameraBackends()`` lists GSTREAMER first in opencv-contrib-python-headless
5.1.0.95), and GStreamer does not take the V4L2 controls below. On Windows msmf is the default because it is
what OpenCV itself picks first (its registry, modules/videoio/src/videoio_registry.cpp, ranks MSMF above
DSHOW) and because Microsoft marks DirectShow a legacy API superseded by Media Foundation; dshow stays
available for cameras MSMF opens slowly (opencv/opencv#17687) or whose controls only DirectShow reaches.

Only V4L2 has been used with a real camera. The dshow, msmf and avfoundation paths below follow OpenCV's
source (modules/videoio/src/cap_dshow.cpp, cap_msmf.cpp, cap_avfoundation_mac.mm; read, not run) and
Microsoft's documentation, and are tested only against fakes with ``sys.platform`` patched: they are
untried on Windows and macOS.

Controls are backend-specific; every refused control makes ``set`` return False, which is an error here
where radiometric capture needs the control:

* v4l2 (docs/devices.md §3.1): ``CAP_PROP_AUTO_EXPOSURE`` = 1 is manual (3 is aperture
  priority; some cameras only honour manual after a detour through 3 [CV-9738]), ``CAP_PROP_EXPOSURE`` is
  in 100 µs units (V4L2_CID_EXPOSURE_ABSOLUTE [KDOC]) and is read back, ``CAP_PROP_AUTO_WB`` = 0 fixes the
  white balance, gain has no physical scale.
* dshow: ``CAP_PROP_AUTO_EXPOSURE`` = 0 is manual (1 is auto), ``CAP_PROP_EXPOSURE`` is DirectShow's
  CameraControl_Exposure, an integer in log2 seconds (n means 2**n s), so exposures snap to powers of two;
  ``CAP_PROP_AUTO_WB`` = 0 fixes the white balance. OpenCV's ``get`` answers -1 both for "not available" and
  for 2**-1 s, so the exposure is not read back: the value set is reported. OpenCV writes a plain exposure
  without the manual flag, which is one more reason AUTO_EXPOSURE = 0 is written first.
* msmf: ``CAP_PROP_AUTO_EXPOSURE`` = 0 is manual (any other value is auto), ``CAP_PROP_EXPOSURE`` is the same
  log2-seconds CameraControl_Exposure, not read back either; OpenCV's MSMF backend has no
  ``CAP_PROP_AUTO_WB``, so the white balance is fixed by writing ``CAP_PROP_TEMPERATURE`` back at its current
  value (MSMF writes VideoProcAmp_WhiteBalance with the manual flag).
* avfoundation: OpenCV's macOS camera backend sets only frame width, height and frame rate, so exposure,
  gain and white balance stay automatic; opening refuses with a DeviceError instead of delivering frames
  whose exposure nobody knows.
* any: the backend OpenCV picked (``getBackendName``) decides which of the above applies; one outside it is
  refused with the backend's name.

On every backend the frames already queued were exposed with the old settings, so ``buffer_frames`` frames
are discarded after any change. A 16-bit raw stream (Y16) needs ``CAP_PROP_FOURCC`` = "Y16 " and
``CAP_PROP_CONVERT_RGB`` = 0 (v4l2 and dshow deliver it as CV_16UC1; msmf is untried). Colour frames arrive
BGR; they are converted to RGB here and nowhere else.

A video file as ``source`` (a path to an existing file, for tests and replays) opens with ``CAP_FFMPEG``
(``CAP_ANY`` where this OpenCV has no FFmpeg, or an explicitly named backend): it has no controls, so
``set_exposure`` and ``set_gain`` only record the nominal values, no frame is discarded, and the end of the
file is a DeviceError.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from labrig.drivers._base import Camera, DeviceIdentity, Frame
from labrig.errors import ConfigError, DeviceError, DeviceTimeout

V4L2_EXPOSURE_UNIT_S = 100e-6  # V4L2_CID_EXPOSURE_ABSOLUTE counts 100 µs [KDOC]
V4L2_MANUAL = 1  # V4L2_EXPOSURE_MANUAL
V4L2_APERTURE_PRIORITY = 3
WIN_MANUAL = 0  # DSHOW and MSMF: CAP_PROP_AUTO_EXPOSURE 0 -> CameraControl_Flags_Manual

#: Rig-file backend names and the ``cv2`` constant each stands for.
BACKENDS: dict[str, str] = {"v4l2": "CAP_V4L2", "dshow": "CAP_DSHOW", "msmf": "CAP_MSMF",
                            "avfoundation": "CAP_AVFOUNDATION", "any": "CAP_ANY"}
#: ``getBackendName()`` answers -> the control semantics used (for ``backend = "any"``).
_CONTROLS_BY_OPENCV_NAME = {"V4L2": "v4l2", "V4L": "v4l2", "DSHOW": "dshow", "MSMF": "msmf",
                            "AVFOUNDATION": "avfoundation"}
VIDEO_FILE_SUFFIXES = (".avi", ".mp4", ".mkv", ".mov", ".m4v", ".webm", ".mjpeg", ".mjpg")


def default_backend(platform: str | None = None) -> str:
    """The backend used when the rig file names none: by ``sys.platform`` (read at call time)."""
    plat = sys.platform if platform is None else platform
    if plat.startswith("linux"):
        return "v4l2"
    if plat == "win32":
        return "msmf"
    if plat == "darwin":
        return "avfoundation"
    return "any"


def resolve_backend(backend: str | None, *, name: str = "camera") -> str:
    """Validate a rig-file ``backend`` (None -> the platform default); ConfigError naming the valid ones."""
    if backend is None:
        return default_backend()
    key = str(backend).strip().lower()
    if key not in BACKENDS:
        raise ConfigError(f"devices.{name}: backend = {backend!r} is not an OpenCV capture backend labrig knows; "
                          f"use one of {', '.join(repr(b) for b in BACKENDS)} (default here: "
                          f"{default_backend()!r})")
    return key


def _is_video_file(source: int | str | os.PathLike[str]) -> bool:
    return isinstance(source, str | os.PathLike) and Path(source).is_file()


class OpenCVCamera(Camera):
    """An OpenCV camera with auto exposure, auto white balance and auto gain off.

    Parameters
    ----------
    name : the device's name in the rig.
    source : camera index (0, 1, ...), a device path / URL OpenCV understands, or a video file.
    backend : "v4l2", "dshow", "msmf", "avfoundation" or "any"; None is the platform's default (module notes).
    raw16 : request the Y16 raw stream without RGB conversion (mono 16-bit frames).
    buffer_frames : frames discarded after a settings change (V4L2 queues 4 by default).
    capture_factory : ``cv2.VideoCapture``-like constructor ``(source, api) -> capture``; tests inject one.
    api : an explicit ``cv2.CAP_*`` preference, overriding ``backend``.
    """

    def __init__(self, name: str, source: int | str = 0, *, backend: str | None = None, raw16: bool = False,
                 buffer_frames: int = 4, exposure_range: tuple[float, float] = (1e-4, 1.0), timeout_s: float = 5.0,
                 capture_factory: Callable[..., Any] | None = None, api: int | None = None) -> None:
        import cv2

        self.name = name
        self._cv2 = cv2
        self.source = source
        self.port = f"opencv:{source}"
        self.raw16 = raw16
        self.buffer_frames = int(buffer_frames)
        self._range = (float(exposure_range[0]), float(exposure_range[1]))
        self.timeout_s = timeout_s
        self.is_file = _is_video_file(source)
        if (not self.is_file and isinstance(source, str) and source.lower().endswith(VIDEO_FILE_SUFFIXES)
                and "://" not in source):
            raise DeviceError(f"video file {source!r} does not exist; check the path in the rig file",
                              device=name, port=self.port)
        if api is not None:
            self.backend = next((b for b, c in BACKENDS.items() if getattr(cv2, c) == api), f"api {api}")
            self._api = int(api)
        elif self.is_file and backend is None:
            ffmpeg = bool(cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG))
            self.backend = "ffmpeg" if ffmpeg else "any"
            self._api = cv2.CAP_FFMPEG if ffmpeg else cv2.CAP_ANY
        else:
            self.backend = resolve_backend(backend, name=name)
            self._api = int(getattr(cv2, BACKENDS[self.backend]))
        factory = capture_factory or cv2.VideoCapture
        self._cap = factory(str(source) if self.is_file else source, self._api)
        if not self._cap.isOpened():
            what = "video file" if self.is_file else "camera"
            raise DeviceError(f"OpenCV cannot open {what} {source!r} with backend {self.backend!r}; check the index "
                              "or path, that no other program holds it, and that this OpenCV build has the backend "
                              f"(backends: {', '.join(BACKENDS)})", device=name, port=self.port)
        self._exposure = float("nan")
        self._gain = float("nan")
        self._stale = 0 if self.is_file else self.buffer_frames
        self._bit_depth = 8
        try:
            self.controls = self._controls()
            self._setup()
        except Exception:
            self.close()
            raise

    def _backend_name(self) -> str:
        cap = self._cap
        return str(cap.getBackendName()) if hasattr(cap, "getBackendName") else "unknown"

    def _controls(self) -> str:
        """Which control semantics apply: "file", "v4l2", "dshow", "msmf" or "avfoundation"."""
        if self.is_file:
            return "file"
        if self.backend in ("v4l2", "dshow", "msmf", "avfoundation"):
            return self.backend
        opened = self._backend_name()
        controls = _CONTROLS_BY_OPENCV_NAME.get(opened.upper())
        if controls is None:
            raise DeviceError(f"OpenCV opened camera {self.source!r} with its {opened} backend, whose exposure "
                              "controls labrig does not know; name the backend in the rig file (backend = "
                              "\"v4l2\", \"dshow\" or \"msmf\")", device=self.name, port=self.port)
        return controls

    def _set(self, prop: int, value: float, what: str, *, required: bool = True) -> bool:
        ok = bool(self._cap.set(prop, value))
        if not ok and required:
            hint = "v4l2-ctl" if self.controls == "v4l2" else "the camera's own settings software"
            raise DeviceError(f"the camera refused {what} = {value} on backend {self.controls} (unsupported "
                              "control); radiometric capture needs it: choose a camera that exposes it or set it "
                              f"with {hint}", device=self.name, port=self.port)
        return ok

    def _setup(self) -> None:
        cv2 = self._cv2
        c = self.controls
        if c == "file":
            return
        if c == "avfoundation":
            raise DeviceError("OpenCV's AVFoundation backend sets only frame width, height and rate, so exposure, "
                              "gain and white balance stay automatic and the frames are not radiometric; use a "
                              "tethered camera (driver = \"rawfolder\") or a UVC camera on Linux", device=self.name,
                              port=self.port)
        if self.raw16:
            self._set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc("Y", "1", "6", " "), "FOURCC Y16")
            self._set(cv2.CAP_PROP_CONVERT_RGB, 0, "CONVERT_RGB")
            self._bit_depth = 16
        if c == "v4l2":
            # Manual exposure; some cameras only honour it after a detour through aperture priority [CV-9738].
            self._set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_APERTURE_PRIORITY, "auto exposure", required=False)
            self._set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_MANUAL, "manual exposure (AUTO_EXPOSURE=1)")
        else:  # dshow, msmf: 0 is CameraControl_Flags_Manual
            self._set(cv2.CAP_PROP_AUTO_EXPOSURE, WIN_MANUAL, "manual exposure (AUTO_EXPOSURE=0)")
        if c == "msmf":  # no CAP_PROP_AUTO_WB in OpenCV's MSMF: write the colour temperature back as manual
            temp = self._cap.get(cv2.CAP_PROP_TEMPERATURE)
            if temp is None or not temp > 0:
                raise DeviceError(f"the camera reports no white-balance temperature ({temp}) on backend msmf, so "
                                  "auto white balance cannot be switched off; try backend = \"dshow\"",
                                  device=self.name, port=self.port)
            self._set(cv2.CAP_PROP_TEMPERATURE, temp, "fixed white balance (TEMPERATURE, manual)")
        else:
            self._set(cv2.CAP_PROP_AUTO_WB, 0, "auto white balance off")
        self._set(cv2.CAP_PROP_GAMMA, 100, "gamma", required=False)

    # -- Camera ------------------------------------------------------------------------------------------
    @property
    def exposure_range(self) -> tuple[float, float]:
        return self._range

    def set_exposure(self, seconds: float) -> float:
        lo, hi = self._range
        if not (lo <= seconds <= hi):
            raise ConfigError(f"{self.name}: exposure {seconds:g} s is outside the camera's {lo:g}..{hi:g} s")
        if self.controls == "file":
            self._exposure = float(seconds)
            return self._exposure
        prop = self._cv2.CAP_PROP_EXPOSURE
        if self.controls == "v4l2":
            units = max(1, round(seconds / V4L2_EXPOSURE_UNIT_S))
            self._set(prop, units, "exposure")
            back = self._cap.get(prop)
            self._exposure = (float(back) if back and back > 0 else units) * V4L2_EXPOSURE_UNIT_S
        else:  # dshow, msmf: log2 seconds; get() cannot tell -1 (0.5 s) from "unavailable", so no read-back
            n = round(math.log2(seconds))
            self._set(prop, n, "exposure (log2 s)")
            self._exposure = 2.0**n
        self._stale = self.buffer_frames
        return self._exposure

    def set_gain(self, gain: float) -> float:
        if self.controls == "file":
            self._gain = float(gain)
            return self._gain
        self._set(self._cv2.CAP_PROP_GAIN, gain, "gain")
        back = self._cap.get(self._cv2.CAP_PROP_GAIN)
        self._gain = float(back) if back is not None and back >= 0 else float(gain)
        self._stale = self.buffer_frames
        return self._gain

    def _read(self) -> np.ndarray:
        t0 = time.monotonic()
        ok, img = self._cap.read()
        if not ok or img is None:
            if self.is_file:
                raise DeviceError(f"end of the video file {self.source!r} (or an undecodable frame)",
                                  device=self.name, port=self.port)
            if time.monotonic() - t0 > self.timeout_s:
                raise DeviceTimeout(f"no frame within {self.timeout_s:g} s", device=self.name, port=self.port)
            raise DeviceTimeout("the camera delivered no frame (dropped or stream stopped); retry, or check "
                                "the cable and that the stream is running", device=self.name, port=self.port)
        return img

    def capture(self) -> Frame:
        while self._stale > 0:  # frames queued before a settings change were exposed with old settings
            self._read()
            self._stale -= 1
        img = self._read()
        if img.ndim == 3 and img.shape[2] == 3:
            img = img[..., ::-1]  # BGR (OpenCV) -> RGB (labrig), at the boundary
        if img.dtype == np.uint8:
            bit_depth, white = 8, 255.0
        elif img.dtype == np.uint16:
            bit_depth, white = self._bit_depth, float(2**self._bit_depth - 1)
        else:
            raise DeviceError(f"unexpected frame type {img.dtype} {img.shape}; use raw16 for Y16 cameras",
                              device=self.name, port=self.port)
        return Frame(data=np.ascontiguousarray(img, dtype=np.uint16), exposure_s=self._exposure, gain=self._gain,
                     black_level=0.0, white_level=white, bit_depth=bit_depth, bayer=None, timestamp=time.time(),
                     meta={"linear": bool(self.raw16), "source": str(self.source), "backend": self.controls})

    def identity(self) -> DeviceIdentity:
        what = "video file" if self.is_file else "UVC camera"
        return DeviceIdentity(driver="opencv", model=f"{what} ({self._backend_name()})", serial=str(self.source),
                              firmware=self._cv2.__version__, port=self.port, extra={"backend": self.backend})

    def state(self) -> dict[str, Any]:
        return {"exposure_s": self._exposure, "gain": self._gain, "raw16": self.raw16, "backend": self.backend,
                "controls": self.controls}

    def close(self) -> None:
        cap, self._cap = getattr(self, "_cap", None), None
        if cap is not None:
            cap.release()


def from_config(name: str, cfg: dict[str, Any]) -> OpenCVCamera:
    rng = cfg.get("exposure_range_s", (1e-4, 1.0))
    backend = cfg.get("backend")
    if backend is not None and not isinstance(backend, str):
        raise ConfigError(f"devices.{name}: backend must be a string, one of {', '.join(repr(b) for b in BACKENDS)}")
    return OpenCVCamera(name, cfg.get("index", cfg.get("source", 0)), backend=backend,
                        raw16=bool(cfg.get("raw16", False)), buffer_frames=int(cfg.get("buffer_frames", 4)),
                        exposure_range=(float(rng[0]), float(rng[1])), timeout_s=float(cfg.get("timeout_s", 5.0)))
