"""UVC / V4L2 cameras through OpenCV ``VideoCapture``, set up for radiometric work.

Facts (docs/devices.md §3.1): on V4L2, ``CAP_PROP_AUTO_EXPOSURE`` = 1 is manual (3 is aperture
priority), ``CAP_PROP_EXPOSURE`` is in 100 µs units, gain has no physical scale, unsupported controls make
``set`` return False, and frames already queued were exposed with the old settings, so ``buffer_frames``
frames are discarded after any change. A 16-bit raw stream (Y16) needs ``CAP_PROP_FOURCC`` = "Y16 " and
``CAP_PROP_CONVERT_RGB`` = 0. Colour frames arrive BGR; they are converted to RGB here and nowhere else.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from labrig.drivers._base import Camera, DeviceIdentity, Frame
from labrig.errors import ConfigError, DeviceError, DeviceTimeout

V4L2_EXPOSURE_UNIT_S = 100e-6  # V4L2_CID_EXPOSURE_ABSOLUTE counts 100 µs [KDOC]
V4L2_MANUAL = 1  # V4L2_EXPOSURE_MANUAL
V4L2_APERTURE_PRIORITY = 3


class OpenCVCamera(Camera):
    """A UVC/V4L2 camera with auto exposure, auto white balance and auto gain off.

    Parameters
    ----------
    name : the device's name in the rig.
    source : camera index (0, 1, ...) or a device path / URL OpenCV understands.
    raw16 : request the Y16 raw stream without RGB conversion (mono 16-bit frames).
    buffer_frames : frames discarded after a settings change (V4L2 queues 4 by default).
    capture_factory : ``cv2.VideoCapture``-like constructor ``(source, api) -> capture``; tests inject one.
    """

    def __init__(self, name: str, source: int | str = 0, *, raw16: bool = False, buffer_frames: int = 4,
                 exposure_range: tuple[float, float] = (1e-4, 1.0), timeout_s: float = 5.0,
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
        factory = capture_factory or cv2.VideoCapture
        self._cap = factory(source, cv2.CAP_V4L2 if api is None else api)
        if not self._cap.isOpened():
            raise DeviceError(f"OpenCV cannot open camera {source!r}; check the index or path and that no other "
                              "program holds it", device=name, port=self.port)
        self._exposure = float("nan")
        self._gain = float("nan")
        self._stale = self.buffer_frames
        self._bit_depth = 8
        try:
            self._setup()
        except Exception:
            self.close()
            raise

    def _set(self, prop: int, value: float, what: str, *, required: bool = True) -> bool:
        ok = bool(self._cap.set(prop, value))
        if not ok and required:
            raise DeviceError(f"the camera refused {what} = {value} (unsupported control); radiometric capture "
                              "needs it: choose a camera that exposes it or set it with v4l2-ctl", device=self.name,
                              port=self.port)
        return ok

    def _setup(self) -> None:
        cv2 = self._cv2
        if self.raw16:
            self._set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc("Y", "1", "6", " "), "FOURCC Y16")
            self._set(cv2.CAP_PROP_CONVERT_RGB, 0, "CONVERT_RGB")
            self._bit_depth = 16
        # Manual exposure; some cameras only honour it after a detour through aperture priority [CV-9738].
        self._set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_APERTURE_PRIORITY, "auto exposure", required=False)
        self._set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_MANUAL, "manual exposure (AUTO_EXPOSURE=1)")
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
        units = max(1, round(seconds / V4L2_EXPOSURE_UNIT_S))
        self._set(self._cv2.CAP_PROP_EXPOSURE, units, "exposure")
        back = self._cap.get(self._cv2.CAP_PROP_EXPOSURE)
        self._exposure = (float(back) if back and back > 0 else units) * V4L2_EXPOSURE_UNIT_S
        self._stale = self.buffer_frames
        return self._exposure

    def set_gain(self, gain: float) -> float:
        self._set(self._cv2.CAP_PROP_GAIN, gain, "gain")
        back = self._cap.get(self._cv2.CAP_PROP_GAIN)
        self._gain = float(back) if back is not None and back >= 0 else float(gain)
        self._stale = self.buffer_frames
        return self._gain

    def _read(self) -> np.ndarray:
        t0 = time.monotonic()
        ok, img = self._cap.read()
        if not ok or img is None:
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
                     meta={"linear": bool(self.raw16), "source": str(self.source)})

    def identity(self) -> DeviceIdentity:
        backend = self._cap.getBackendName() if hasattr(self._cap, "getBackendName") else "unknown"
        return DeviceIdentity(driver="opencv", model=f"UVC camera ({backend})", serial=str(self.source),
                              firmware=self._cv2.__version__, port=self.port)

    def state(self) -> dict[str, Any]:
        return {"exposure_s": self._exposure, "gain": self._gain, "raw16": self.raw16}

    def close(self) -> None:
        cap, self._cap = getattr(self, "_cap", None), None
        if cap is not None:
            cap.release()


def from_config(name: str, cfg: dict[str, Any]) -> OpenCVCamera:
    rng = cfg.get("exposure_range_s", (1e-4, 1.0))
    return OpenCVCamera(name, cfg.get("index", cfg.get("source", 0)), raw16=bool(cfg.get("raw16", False)),
                        buffer_frames=int(cfg.get("buffer_frames", 4)), exposure_range=(float(rng[0]), float(rng[1])),
                        timeout_s=float(cfg.get("timeout_s", 5.0)))
