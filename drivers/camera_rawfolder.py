"""A tethered camera that writes RAW files (DNG, CR2, NEF, ARW, ...) into a folder, decoded with rawpy.

The tethering software (or ``trigger_cmd``, e.g. gphoto2) takes the picture; this driver waits for the new
file, decodes it with rawpy and returns the raw Bayer mosaic with its black and white levels — no demosaic,
no gamma, no auto brightness (docs/devices.md §3.3). ``linear_rgb`` gives the demosaiced linear
image LibRaw would make with every automatic adjustment off, for users who want one.

Files already in the folder when the camera opens are never mistaken for new captures.

White (saturation) level. A RAW container's maximum is not where the sensor stops being linear: a Sony ARW
declares 15360 inside a 14-bit container (16383), so counts between the two are clipped, not measured.
LibRaw reads such a declaration into ``color.linear_max[4]`` (per CFA colour, black not subtracted; 0 where
the file declares none: Sony tag 0x787f, Canon SpecularWhiteLevel, the DNG LinearResponseLimit tag, ...),
exposed by rawpy as ``camera_white_level_per_channel`` (None unless all four are > 0); rawpy's
``white_level`` is LibRaw's ``color.maximum``, the format maximum. :func:`white_levels` takes, per colour,
the declared level where there is one and the format maximum otherwise (never above the format maximum).
``Frame.white_level`` is one number, so the frame carries the *lowest* level of the colours in the CFA
pattern: a pixel at or above it may be clipped, which over-masks a few counts of the other colours rather
than letting clipped pixels through as valid. The per-colour levels travel in ``Frame.meta``
(``white_level_per_channel``, ``white_level_tile`` for :func:`labrig.analysis.raw.linearize`).
"""

from __future__ import annotations

import fnmatch
import os
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labrig.drivers._base import Camera, DeviceIdentity, Frame
from labrig.errors import ConfigError, DeviceError, DeviceTimeout, ReplyError


def white_levels(format_max: float, declared: Sequence[float] | None, black: Sequence[float],
                 channels: Iterable[int] | None = None) -> tuple[float, list[float], str]:
    """Saturation level of a RAW file: the conservative single level, the per-colour levels, their source.

    Parameters
    ----------
    format_max : the format maximum (rawpy ``white_level``, LibRaw ``color.maximum``).
    declared : per-colour linear maxima the file declares (rawpy ``camera_white_level_per_channel``,
        LibRaw ``color.linear_max``), indexed like ``black_level_per_channel``; None, or 0 for a colour,
        where the file declares none. A declared level at or below that colour's black level is ignored.
    black : per-colour black levels (rawpy ``black_level_per_channel``).
    channels : colour indices present in the CFA pattern (default: all).

    Returns
    -------
    white : the lowest level of the present colours (a pixel at or above it may be clipped).
    per_channel : one level per colour index, ``min(declared, format_max)`` or ``format_max``.
    source : "linear_max" where a declaration lowered a present colour's level below the format
        maximum, else "format".
    """
    fmt = float(format_max)
    per = [fmt] * max(4, len(black))
    lowered: set[int] = set()
    if declared is not None:
        for c, v in enumerate(declared):
            if c >= len(per):
                break
            v = float(v)
            if np.isfinite(v) and v > 0 and (c >= len(black) or v > float(black[c])):
                per[c] = min(v, fmt)
                if v < fmt:
                    lowered.add(c)
    used = sorted(set(int(c) for c in channels)) if channels is not None else list(range(len(per)))
    used = [c for c in used if 0 <= c < len(per)] or list(range(len(per)))
    white = min(per[c] for c in used)
    return white, per, ("linear_max" if lowered & set(used) else "format")


def decode_raw(source: str | Path | Any) -> dict[str, Any]:
    """Decode a RAW file (path or binary file object) to the raw mosaic and its levels.

    Returns a dict with ``mosaic`` (uint16, visible area), ``bayer`` (e.g. "RGGB") or None,
    ``black_level`` (per CFA colour, already including the common black), ``white_level`` (the lowest
    per-colour saturation level, see :func:`white_levels`), ``white_level_per_channel`` (per CFA colour, indexed
    like ``black_level``), ``white_level_tile`` (2x2 raster-order levels for a Bayer mosaic, else None),
    ``white_level_source`` ("linear_max" or "format"), ``format_max`` and ``bit_depth`` (of the format maximum).
    """
    import rawpy

    try:
        raw = rawpy.imread(str(source) if isinstance(source, str | Path) else source)
    except (rawpy.LibRawError, OSError) as err:  # type: ignore[attr-defined]
        raise ReplyError(f"the RAW file does not decode ({type(err).__name__}: {err}); is it complete?",
                         reply=str(source).encode()) from err
    with raw:
        mosaic = raw.raw_image_visible.copy()  # a view into LibRaw memory: copy before closing
        pattern = raw.raw_pattern
        desc = raw.color_desc.decode()
        bayer = None
        if pattern is not None and pattern.shape == (2, 2):
            bayer = "".join(desc[int(i)] for i in pattern.ravel())  # color_desc "RGBG": index 3 is green 2
        black = [float(b) for b in raw.black_level_per_channel]
        fmt = float(raw.white_level)
        declared = raw.camera_white_level_per_channel
    channels = [int(i) for i in np.asarray(pattern).ravel()] if pattern is not None else range(min(4, len(desc)))
    white, per, src = white_levels(fmt, declared, black, channels)
    tile = np.asarray(per)[np.asarray(pattern)].tolist() if bayer is not None else None
    bits = int(np.ceil(np.log2(fmt + 1)))
    return {"mosaic": mosaic.astype(np.uint16, copy=False), "bayer": bayer, "black_level": black,
            "white_level": white, "white_level_per_channel": per, "white_level_tile": tile,
            "white_level_source": src, "format_max": fmt, "bit_depth": bits}


def linear_rgb(path: str | Path, *, half_size: bool = True) -> np.ndarray:
    """Demosaiced linear RGB (uint16) with no gamma, no auto brightness, no white balance, no rescaling."""
    import rawpy

    with rawpy.imread(str(path)) as raw:
        return raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, output_color=rawpy.ColorSpace.raw,
                               user_wb=[1, 1, 1, 1], no_auto_scale=True, half_size=half_size,
                               adjust_maximum_thr=0.0)


class RawFolderCamera(Camera):
    """Frames from RAW files appearing in a folder.

    Parameters
    ----------
    folder : where the tethering software writes.
    pattern : file name pattern of the RAW files (``*.dng``; case-insensitive).
    trigger : called with (exposure_s, gain) to take a picture (tests and scripted tethering).
    trigger_cmd : instead of ``trigger``, a command run for each capture; ``{exposure_s}``, ``{gain}`` and
        ``{folder}`` are substituted, e.g. ``["gphoto2", "--set-config", "shutterspeed={exposure_s}",
        "--capture-image-and-download", "--filename", "{folder}/%Y%m%d%H%M%S.%C"]``.
    settle_s : a file must keep its size this long before it is read (the writer may still be writing).
    """

    def __init__(self, name: str, folder: str | Path, *, pattern: str = "*.dng", timeout_s: float = 30.0,
                 trigger: Callable[[float, float], None] | None = None, trigger_cmd: list[str] | None = None,
                 exposure_range: tuple[float, float] = (1 / 8000, 30.0), settle_s: float = 0.05,
                 poll_s: float = 0.02, model: str = "tethered camera", serial: str = "") -> None:
        self.name = name
        self.folder = Path(folder)
        self.port = f"folder:{self.folder}"
        if not self.folder.is_dir():
            raise DeviceError(f"folder {self.folder} does not exist; create it or point the tethering software "
                              "and the rig file at the same folder", device=name, port=self.port)
        self.pattern = pattern.lower()
        self.timeout_s = float(timeout_s)
        self.trigger = trigger
        self.trigger_cmd = trigger_cmd
        self._range = (float(exposure_range[0]), float(exposure_range[1]))
        self.settle_s = settle_s
        self.poll_s = poll_s
        self._model = model
        self._serial = serial
        self._seen = set(self._listing())
        self._exposure = 0.01
        self._gain = 1.0
        self._last: dict[str, Any] = {}

    def _listing(self) -> list[str]:
        return sorted(e.name for e in os.scandir(self.folder)
                      if e.is_file() and fnmatch.fnmatch(e.name.lower(), self.pattern))

    @property
    def exposure_range(self) -> tuple[float, float]:
        return self._range

    def set_exposure(self, seconds: float) -> float:
        lo, hi = self._range
        if not (lo <= seconds <= hi):
            raise ConfigError(f"{self.name}: exposure {seconds:g} s is outside {lo:g}..{hi:g} s")
        self._exposure = float(seconds)
        return self._exposure

    def set_gain(self, gain: float) -> float:
        if gain <= 0:
            raise ConfigError(f"{self.name}: gain must be positive, not {gain}")
        self._gain = float(gain)
        return self._gain

    def _fire(self) -> None:
        if self.trigger is not None:
            self.trigger(self._exposure, self._gain)
        elif self.trigger_cmd:
            cmd = [a.format(exposure_s=self._exposure, gain=self._gain, folder=self.folder) for a in self.trigger_cmd]
            try:
                subprocess.run(cmd, check=True, capture_output=True, timeout=self.timeout_s)
            except (OSError, subprocess.SubprocessError) as err:
                raise DeviceError(f"trigger command {cmd[0]!r} failed: {err}", device=self.name,
                                  port=self.port) from err

    def wait_for_file(self) -> Path:
        """Block until a new RAW file has appeared and stopped growing; returns its path."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            new = [n for n in self._listing() if n not in self._seen]
            if new:
                path = self.folder / new[0]
                size = path.stat().st_size
                time.sleep(self.settle_s)
                if path.stat().st_size == size and size > 0:
                    self._seen.add(new[0])
                    return path
                continue
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"no new {self.pattern} file in {self.folder} within {self.timeout_s:g} s; "
                                    "is the tethering software writing there?", device=self.name, port=self.port)
            time.sleep(self.poll_s)

    def capture(self) -> Frame:
        self._fire()
        path = self.wait_for_file()
        d = decode_raw(path)
        self._last = {"file": path.name, "bit_depth": d["bit_depth"], "white_level": d["white_level"],
                      "white_level_source": d["white_level_source"]}
        black = float(np.mean(d["black_level"]))
        meta = {"file": path.name, "black_level_per_channel": d["black_level"],
                "white_level_per_channel": d["white_level_per_channel"], "white_level_tile": d["white_level_tile"],
                "white_level_source": d["white_level_source"], "format_max": d["format_max"]}
        return Frame(data=d["mosaic"], exposure_s=self._exposure, gain=self._gain, black_level=black,
                     white_level=d["white_level"], bit_depth=d["bit_depth"], bayer=d["bayer"],
                     timestamp=time.time(), meta=meta)

    def identity(self) -> DeviceIdentity:
        return DeviceIdentity(driver="rawfolder", model=self._model, serial=self._serial, firmware="", port=self.port)

    def state(self) -> dict[str, Any]:
        return {"exposure_s": self._exposure, "gain": self._gain, "files_seen": len(self._seen), **self._last}

    def close(self) -> None:
        self.trigger = None


def from_config(name: str, cfg: dict[str, Any]) -> RawFolderCamera:
    if "folder" not in cfg:
        raise ConfigError(f"devices.{name}: a rawfolder camera needs folder = \"...\" (where the RAW files arrive)")
    rng = cfg.get("exposure_range_s", (1 / 8000, 30.0))
    return RawFolderCamera(name, cfg["folder"], pattern=str(cfg.get("pattern", "*.dng")),
                           timeout_s=float(cfg.get("timeout_s", 30.0)), trigger_cmd=cfg.get("trigger_cmd"),
                           exposure_range=(float(rng[0]), float(rng[1])), model=str(cfg.get("model", "tethered camera")),
                           serial=str(cfg.get("serial", "")))
