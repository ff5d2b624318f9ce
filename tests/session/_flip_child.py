"""Child of test_metadata_damage: flips one bit at a time in a session file and checks each damaged copy.

Usage: ``python _flip_child.py SESSION N SEED``. Prints ``offset <n>`` before each flip (so that a hang is
located) and a JSON tally as its last line; exits non-zero on the first flip that breaks the contract.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np

from labrig.errors import ArchiveError
from labrig.session import open_session
from labrig.ui.cli import main


def reader_view(path) -> str:
    """A digest of everything a reader of the session sees."""
    h = hashlib.sha256()
    with open_session(path) as s:
        h.update(repr((s.protocol, s.protocol_text, s.operator, s.rig_toml, s.sim_config, s.seed, s.status,
                       s.status_reason, s.extra, s.provenance, s.steps, s.samples(), s.instruments())).encode())
        h.update(repr(sorted((n, s.calibration(n)) for n in s.calibrations())).encode())
        for c in s.captures(superseded=True):
            h.update(repr((c.name, c.kind, c.sample, c.step, c.checksum, c.n_frames, c.frame_shape, c.attrs,
                           c.superseded, c.attempt, c.created)).encode())
            h.update(c.frames.tobytes())
            h.update(repr(sorted((k, v.tolist()) for k, v in c.per_frame.items())).encode())
        for a in sorted(s.analyses()):
            arrays, attrs = s.analysis(a)
            h.update(repr((a, sorted(attrs.items()))).encode())
            for k in sorted(arrays):
                h.update(k.encode() + arrays[k].tobytes())
    return h.hexdigest()



def run(path: Path, n: int, seed: int) -> dict[str, int]:
    want = reader_view(path)
    data = path.read_bytes()
    rng = np.random.default_rng(seed)
    offsets = rng.choice(len(data), size=min(n, len(data)), replace=False)
    tally = {"detected": 0, "harmless": 0, "refused": 0}
    work = path.with_name("damaged.h5")
    for off in offsets:
        print(f"offset {off}", flush=True)
        bad = bytearray(data)
        bad[int(off)] ^= 1 << int(rng.integers(8))
        work.write_bytes(bytes(bad))
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            rc = main(["verify", str(work)])
            assert main(["inspect", str(work)]) in (0, 1)
        assert rc in (0, 1)
        try:
            view = reader_view(work)
        except ArchiveError:
            assert rc == 1, f"offset {off}: opening fails but verify said OK"
            tally["refused"] += 1
            continue
        if rc == 0:
            assert view == want, f"offset {off}: verify said OK but a reader sees other values"
            tally["harmless"] += 1
        else:
            tally["detected"] += 1
    return tally


if __name__ == "__main__":
    print(json.dumps(run(Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))))
