"""Property: whatever valid capture goes in comes out unchanged, on both stores (write then read)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import xxhash
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from labrig.session import MemorySession, create_session, open_session

HDR = dict(protocol="p", protocol_text="", operator="o", rig_toml="", steps=["a"])

shapes = st.one_of(hnp.array_shapes(min_dims=3, max_dims=3, min_side=1, max_side=9),
                   st.tuples(st.integers(1, 3), st.integers(1, 6), st.integers(1, 6), st.just(3)))
floats = st.floats(allow_nan=False, allow_infinity=False, width=64)
text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=8)


@st.composite
def capture(draw):
    shape = draw(shapes)
    n = shape[0]
    frames = draw(hnp.arrays(np.uint16, shape))
    per_frame = {
        "exposure_s": draw(st.lists(floats, min_size=n, max_size=n)),
        "laser_on": draw(st.lists(st.booleans(), min_size=n, max_size=n)),
        "laser_line": draw(st.lists(text, min_size=n, max_size=n)),
        "count": draw(st.lists(st.integers(-(2**62), 2**62), min_size=n, max_size=n)),
    }
    attrs = draw(st.dictionaries(st.sampled_from(["a", "b_c", "D", "unit"]),
                                 st.one_of(floats, st.integers(-(2**62), 2**62), st.booleans(), text,
                                           st.lists(floats, max_size=4), st.lists(text, min_size=1, max_size=3)),
                                 max_size=4))
    compression = draw(st.sampled_from(["gzip", "lzf", "scaleoffset", "none"]))
    return frames, per_frame, attrs, compression


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(capture())
def test_write_then_read_is_identity(cap):
    frames, per_frame, attrs, compression = cap
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.h5"
        for s in (MemorySession(**HDR), create_session(path, **HDR, compression=compression, durable=False)):
            s.begin_step("a")
            name = s.add_capture("x", frames, per_frame, sample=None, step="a", attrs=attrs)
            if s.path is not None:
                s.close()
                s = open_session(path)
            c = s.capture(name)
            np.testing.assert_array_equal(c.frames, frames)
            digests = [xxhash.xxh3_128(x.astype("<u2").tobytes()).digest() for x in frames]
            assert c.checksum == xxhash.xxh3_128(b"".join(digests)).hexdigest()
            pf = c.per_frame
            assert pf["exposure_s"].tolist() == per_frame["exposure_s"]
            assert pf["laser_on"].tolist() == per_frame["laser_on"]
            assert pf["laser_line"].tolist() == per_frame["laser_line"]
            assert pf["count"].tolist() == per_frame["count"]
            assert c.attrs == {k: ([float(x) for x in v] if isinstance(v, list) and v and
                                   isinstance(v[0], float) else v) for k, v in attrs.items()}
            assert s.verify() == []
            s.close()
