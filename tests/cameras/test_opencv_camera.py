"""OpenCV camera driver: radiometric set-up, exposure units, stale-frame discard, BGR->RGB at the boundary,
the capture backend per platform and rig file, and video files as a source."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from labrig.drivers.camera_opencv import V4L2_MANUAL, OpenCVCamera, from_config  # noqa: E402
from labrig.errors import ConfigError, DeviceError, DeviceTimeout  # noqa: E402


class FakeV4L2:
    """Behaves like cv2.VideoCapture on a V4L2 UVC camera: controls in raw V4L2 units, queued frames."""

    def __init__(self, source: object, api: int, *, refuse: set[int] | None = None) -> None:
        self.props: dict[int, float] = {}
        self.log: list[tuple[str, int, float]] = []
        self.refuse = refuse or set()
        self.opened = True
        self.queue: list[float] = [0.0] * 4  # exposures the queued frames were taken with
        self.drop_next = False

    def isOpened(self) -> bool:  # OpenCV's name
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.log.append(("set", prop, value))
        if prop in self.refuse:
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, -1.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.drop_next:
            self.drop_next = False
            return False, None
        exp = self.queue.pop(0)
        self.queue.append(self.props.get(cv2.CAP_PROP_EXPOSURE, 0.0))
        img = np.zeros((4, 6, 3), np.uint8)
        img[..., 0] = 10  # B
        img[..., 2] = 200  # R
        img[0, 0, 1] = min(255, int(exp)) % 256  # G carries the exposure the frame was taken with (mod 256)
        return True, img

    def release(self) -> None:
        self.opened = False


def make(**kw: object) -> tuple[OpenCVCamera, FakeV4L2]:
    holder: dict[str, FakeV4L2] = {}

    def factory(source: object, api: int) -> FakeV4L2:
        holder["cap"] = FakeV4L2(source, api, **kw)  # type: ignore[arg-type]
        return holder["cap"]

    cam = OpenCVCamera("cam", 0, backend="v4l2", capture_factory=factory)
    return cam, holder["cap"]


def test_setup_turns_automatics_off_in_v4l2_units() -> None:
    cam, cap = make()
    assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == V4L2_MANUAL
    assert cap.props[cv2.CAP_PROP_AUTO_WB] == 0
    assert cam.set_exposure(0.0123) == pytest.approx(0.0123)
    assert cap.props[cv2.CAP_PROP_EXPOSURE] == 123  # 100 µs units
    cam.close()
    assert not cap.opened


def test_frames_exposed_before_a_change_are_discarded_and_rgb_order() -> None:
    cam, cap = make()
    cam.set_exposure(0.01)
    f = cam.capture()
    assert f.data[0, 0, 1] == 100  # taken with the new exposure (100 units), not a queued old one
    assert f.data.dtype == np.uint16 and f.bayer is None
    assert f.data[1, 1, 0] == 200 and f.data[1, 1, 2] == 10  # R first
    cam.close()


def test_refused_manual_exposure_is_a_clear_error() -> None:
    with pytest.raises(DeviceError, match="manual exposure"):
        make(refuse={cv2.CAP_PROP_AUTO_EXPOSURE})


def test_dropped_frame_is_a_timeout() -> None:
    cam, cap = make()
    cam.set_exposure(0.01)
    cam.capture()
    cap.drop_next = True
    with pytest.raises(DeviceTimeout, match="no frame"):
        cam.capture()
    assert cam.capture().data.shape == (4, 6, 3)
    cam.close()


# -- backend choice (other platforms cannot run here: sys.platform and cv2.VideoCapture are patched) -----------


class FakeCamera(FakeV4L2):
    """A capture for any backend: records the API preference; ``backend_name`` is what getBackendName says."""

    def __init__(self, source: object, api: int, *, backend_name: str = "V4L2", temperature: float = 4600.0,
                 refuse: set[int] | None = None) -> None:
        super().__init__(source, api, refuse=refuse)
        self.source, self.api, self.backend_name = source, api, backend_name
        if temperature > 0:
            self.props[cv2.CAP_PROP_TEMPERATURE] = temperature

    def getBackendName(self) -> str:
        return self.backend_name


class Opened(list[FakeCamera]):
    """The captures the driver opened, in order; ``options`` go to the next FakeCamera."""

    def __init__(self) -> None:
        super().__init__()
        self.options: dict[str, object] = {}


@pytest.fixture
def opened(monkeypatch: pytest.MonkeyPatch) -> Opened:
    """Patch cv2.VideoCapture to record the API preference the driver passes."""
    caps = Opened()

    def video_capture(source: object, api: int = cv2.CAP_ANY) -> FakeCamera:
        caps.append(FakeCamera(source, api, **caps.options))  # type: ignore[arg-type]
        return caps[-1]

    monkeypatch.setattr(cv2, "VideoCapture", video_capture)
    return caps


@pytest.mark.parametrize(("platform", "api"), [("linux", cv2.CAP_V4L2), ("win32", cv2.CAP_MSMF),
                                               ("darwin", cv2.CAP_AVFOUNDATION), ("freebsd14", cv2.CAP_ANY)])
def test_platform_default_backend(monkeypatch: pytest.MonkeyPatch, opened: Opened, platform: str,
                                  api: int) -> None:
    monkeypatch.setattr(sys, "platform", platform)
    try:
        from_config("cam", {"index": 0}).close()
    except DeviceError as err:  # macOS: OpenCV's AVFoundation has no exposure controls, refused after opening
        assert platform == "darwin" and "AVFoundation" in str(err)
    else:
        assert platform != "darwin"
    assert [c.api for c in opened] == [api]
    assert not opened[0].opened  # released, also when refused


@pytest.mark.parametrize(("backend", "api"), [("v4l2", cv2.CAP_V4L2), ("dshow", cv2.CAP_DSHOW),
                                              ("MSMF", cv2.CAP_MSMF), ("any", cv2.CAP_ANY)])
def test_rig_file_backend_overrides_the_platform(monkeypatch: pytest.MonkeyPatch, opened: Opened,
                                                 backend: str, api: int) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    cam = from_config("cam", {"index": 1, "backend": backend})
    assert opened[0].api == api and opened[0].source == 1
    assert cam.state()["backend"] == backend.lower() and cam.identity().extra["backend"] == backend.lower()
    cam.close()


def test_unknown_backend_is_a_config_error_naming_the_valid_ones(opened: Opened) -> None:
    with pytest.raises(ConfigError, match="'v4l2', 'dshow', 'msmf', 'avfoundation', 'any'") as err:
        from_config("cam", {"index": 0, "backend": "directshow"})
    assert "devices.cam" in str(err.value) and "'directshow'" in str(err.value)
    with pytest.raises(ConfigError, match="backend must be a string"):
        from_config("cam", {"index": 0, "backend": 700})
    assert opened == []  # refused before touching a camera


@pytest.mark.parametrize("backend", ["dshow", "msmf"])
def test_windows_backends_manual_exposure_in_log2_seconds(opened: Opened, backend: str) -> None:
    cam = from_config("cam", {"index": 0, "backend": backend})
    cap = opened[0]
    assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 0  # 0 is manual on DSHOW and MSMF (1 would be auto)
    assert V4L2_MANUAL not in [v for _, p, v in cap.log if p == cv2.CAP_PROP_AUTO_EXPOSURE]
    if backend == "dshow":
        assert cap.props[cv2.CAP_PROP_AUTO_WB] == 0
    else:  # MSMF has no AUTO_WB: the current colour temperature is written back as a manual setting
        assert cv2.CAP_PROP_AUTO_WB not in cap.props
        assert ("set", cv2.CAP_PROP_TEMPERATURE, 4600.0) in cap.log
    assert cam.set_exposure(0.01) == 2.0**-7  # snapped to the nearest power of two
    assert cap.props[cv2.CAP_PROP_EXPOSURE] == -7
    assert cam.set_exposure(0.5) == 0.5 and cap.props[cv2.CAP_PROP_EXPOSURE] == -1
    f = cam.capture()  # the stale-frame discard works the same
    assert f.data[0, 0, 1] == -1 % 256 and f.exposure_s == 0.5 and f.meta["backend"] == backend
    cam.close()


def test_msmf_without_a_colour_temperature_is_refused(opened: Opened) -> None:
    opened.options["temperature"] = -1.0
    with pytest.raises(DeviceError, match="white-balance"):
        from_config("cam", {"index": 0, "backend": "msmf"})
    assert not opened[0].opened


@pytest.mark.parametrize(("name", "controls"), [("V4L2", "v4l2"), ("MSMF", "msmf"), ("DSHOW", "dshow")])
def test_any_takes_the_controls_of_the_backend_opencv_chose(opened: Opened, name: str,
                                                            controls: str) -> None:
    opened.options["backend_name"] = name
    cam = from_config("cam", {"index": 0, "backend": "any"})
    assert cam.controls == controls
    manual = V4L2_MANUAL if controls == "v4l2" else 0
    assert opened[0].props[cv2.CAP_PROP_AUTO_EXPOSURE] == manual
    cam.close()


def test_any_refuses_a_backend_without_known_controls(opened: Opened) -> None:
    opened.options["backend_name"] = "GSTREAMER"
    with pytest.raises(DeviceError, match="GSTREAMER"):
        from_config("cam", {"index": 0, "backend": "any"})
    assert not opened[0].opened


# -- a video file as the source ----------------------------------------------------------------------------


def _write_clip(path: Path, n: int = 3) -> list[np.ndarray]:
    """A tiny BGR clip (lossless FFV1 where this OpenCV's FFmpeg has it, else MJPG); returns the frames."""
    frames = []
    for i in range(n):
        img = np.zeros((24, 32, 3), np.uint8)
        img[..., 0] = 10  # B
        img[..., 2] = 200  # R
        img[:, :, 1] = 40 * (i + 1)  # G tells the frames apart
        frames.append(img)
    for fourcc in ("FFV1", "MJPG"):
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (32, 24))
        if w.isOpened():
            for img in frames:
                w.write(img)
            w.release()
            return frames
    pytest.skip("this OpenCV can write neither FFV1 nor MJPG video")


def test_video_file_source_replays_frames_in_rgb(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    clip = tmp_path / "clip.avi"
    written = _write_clip(clip)
    apis: list[int] = []
    real = cv2.VideoCapture

    def recording(source: object, api: int = cv2.CAP_ANY) -> object:
        apis.append(api)
        return real(source, api)

    monkeypatch.setattr(cv2, "VideoCapture", recording)
    cam = from_config("cam", {"source": str(clip)})
    ffmpeg = cv2.videoio_registry.hasBackend(cv2.CAP_FFMPEG)
    assert apis == [cv2.CAP_FFMPEG if ffmpeg else cv2.CAP_ANY]
    assert cam.controls == "file" and cam.backend == ("ffmpeg" if ffmpeg else "any")
    assert "video file" in cam.identity().model
    assert cam.set_exposure(0.02) == 0.02 and cam.set_gain(2.0) == 2.0  # nominal: a file has no controls
    for img in written:  # no frame is discarded after a "settings change"
        f = cam.capture()
        assert f.data.shape == (24, 32, 3) and f.data.dtype == np.uint16 and f.white_level == 255
        np.testing.assert_allclose(f.data.astype(int), img[..., ::-1].astype(int), atol=6)  # RGB, not BGR
        assert f.exposure_s == 0.02
    with pytest.raises(DeviceError, match="end of the video file"):
        cam.capture()
    cam.close()


def test_missing_video_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="does not exist"):
        from_config("cam", {"source": str(tmp_path / "nothing.avi")})
