"""The free-disk check before a run or a resume starts capturing (issue 13, item 6).

The session's size is estimated from the dry run's frame count (an upper bound) and the frame size: frames
are stored as 16-bit counts, width x height x 2 bytes. While a session runs, each capture is committed raw
(uncompressed) to the side folder ``SESSION.h5.wal/``; at the end the session folds them into a copy of the
file, which is compressed at best, and only then deletes the side folder. So at that moment both copies exist:
the check asks for twice the raw size, plus a margin for metadata and the journal.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from labrig.errors import ConfigError

#: frame size assumed when the rig states none: a 24-megapixel RAW sensor (6000 x 4000), common in cameras
ASSUMED_SIZE = (6000, 4000)
BYTES_PER_SAMPLE = 2  # 16-bit counts
COPIES = 2  # the raw parts and the consolidated file exist together at the end
MARGIN_BYTES = 64 * 2**20  # metadata, the journal, HDF5's own overhead
OPTION = "--skip-disk-check"


@dataclass(frozen=True)
class DiskPlan:
    frames: int
    width: int
    height: int
    size_source: str  # where the frame size came from
    needed: int  # bytes
    folder: Path
    free: int  # bytes

    @property
    def fits(self) -> bool:
        return self.needed <= self.free


def needed_bytes(frames: int, width: int, height: int) -> int:
    return COPIES * max(frames, 0) * width * height * BYTES_PER_SAMPLE + MARGIN_BYTES


def _existing_folder(path: Path) -> Path:
    """The folder the session file goes in, or its nearest existing ancestor (where the space is counted)."""
    folder = path.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def plan(output: str | Path, frames: int, size: tuple[int, int] | None) -> DiskPlan:
    if size is None:
        w, h = ASSUMED_SIZE
        source = (f"assumed {w} x {h} (the rig states no frame size: give resolution = [WIDTH, HEIGHT] in the "
                  "camera's table)")
    else:
        (w, h), source = size, "from the rig"
    folder = _existing_folder(Path(output))
    free = shutil.disk_usage(folder).free
    return DiskPlan(frames, w, h, source, needed_bytes(frames, w, h), folder, free)


def _mb(n: int) -> str:
    return f"{n / 1e6:,.0f} MB" if n >= 1e7 else f"{n / 1e6:.1f} MB"


def check_free_space(output: str | Path, frames: int, size: tuple[int, int] | None, *, command: str) -> DiskPlan:
    """Refuse (ConfigError naming needed, free and the folder) when the disk cannot hold the session."""
    p = plan(output, frames, size)
    if not p.fits:
        raise ConfigError(
            f"the disk cannot hold this session: it needs up to {_mb(p.needed)} ({p.frames} frames of "
            f"{p.width} x {p.height} pixels, {p.size_source}; the raw captures and the consolidated file "
            f"exist together at the end), and {p.folder} has {_mb(p.free)} free. Free space, write the session "
            f"to another disk, or pass {OPTION} to {command} anyway", source=str(p.folder))
    return p
