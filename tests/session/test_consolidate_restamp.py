"""Consolidation restamps only what it changed (labrig.archive.store_hdf5.Hdf5Store._unchanged, h5meta.stamp(keep=))
and copies each new analysis group whole from its part: the file must read and verify as if every object had been
rewritten and restamped (every stored digest equal to the digest of what a reader sees)."""

from __future__ import annotations

import h5py
import numpy as np

from labrig.archive import h5meta
from labrig.archive.h5layout import from_h5, write_analysis_group
from labrig.session import create_session, open_session


def digests_hold(path) -> list[str]:
    """Objects whose stored digest differs from a fresh digest of them (or that have none)."""
    bad = []
    with h5py.File(path, "r") as f:
        assert "meta_digests" in f.attrs
        for p, obj in h5meta._objects(f):
            stored = obj.attrs.get(h5meta.DIGEST_ATTR)
            if stored is None or (stored.decode() if isinstance(stored, bytes) else str(stored)) != \
                    h5meta.object_digest(obj):
                bad.append(p)
    return bad


def _session(path, mk):
    s = create_session(path, protocol="pair", protocol_text="p", operator="op", rig_toml="[rig]", steps=["a", "b"])
    s.add_sample("P1", "phantom")
    s.begin_step("a")
    s.add_capture("dark", mk.frames(3, 10, 12), mk.per_frame(3), sample="P1", step="a", attrs={"k": 1})
    s.close()


def test_later_consolidations_keep_every_digest_true(tmp_path, mk):
    p = tmp_path / "s.h5"
    _session(p, mk)
    assert digests_hold(p) == []
    # an analysis, then one below it, then the upper one replaced (its child must stay), then a capture
    # superseded (an interrupted step begun again): a stored capture whose flag changes is restamped
    steps = [
        lambda s: s.write_analysis("fit/P1", {"x": np.arange(10.0)}, {"m": "dipole", "w": ["a", "bb"]},
                                   sources=["0001_dark"], fingerprint="fp1"),
        lambda s: s.write_analysis("fit/P1/sub", {"y": np.ones((3, 2))}, {"m": "x"}, sources=["fit/P1"],
                                   fingerprint="fp2"),
        lambda s: s.write_analysis("fit/P1", {"x": np.arange(5.0), "z": np.zeros(2)}, {"m": "sog"},
                                   sources=["0001_dark"], fingerprint="fp3"),
        lambda s: s.begin_step("a"),
        lambda s: s.write_analysis("other", {"q": np.arange(6000.0)}, {"n": 3}, sources=["0001_dark"],
                                   fingerprint="fp4"),
    ]
    for step in steps:
        with open_session(p, "a") as s:
            step(s)
        assert digests_hold(p) == []
        with open_session(p, "r") as s:
            assert s.verify() == []
    with open_session(p, "r") as s:
        arrays, attrs = s.analysis("fit/P1")
        assert sorted(arrays) == ["x", "z"] and attrs["m"] == "sog" and attrs["fingerprint"] == "fp3"
        np.testing.assert_array_equal(arrays["x"], np.arange(5.0))
        arrays, attrs = s.analysis("fit/P1/sub")
        np.testing.assert_array_equal(arrays["y"], np.ones((3, 2)))
        assert s.analysis("other")[0]["q"].shape == (6000,)
        assert [c.name for c in s.captures()] == []  # superseded: hidden
    with h5py.File(p, "r") as f:
        assert bool(f["session/captures/0001_dark"].attrs["superseded"])


def test_a_damaged_digest_of_a_kept_object_is_still_found(tmp_path, mk):
    p = tmp_path / "s.h5"
    _session(p, mk)
    with h5py.File(p, "a") as f:  # a flipped attribute in a stored capture, its digest left as it was
        f["session/captures/0001_dark"].attrs["k"] = np.int64(2)
    with open_session(p, "a") as s:
        s.write_analysis("fit/P1", {"x": np.arange(3.0)}, {}, sources=["0001_dark"], fingerprint="fp")
    # the consolidation did not restamp the capture over the damage
    assert "/session/captures/0001_dark" in digests_hold(p)
    with open_session(p, "r") as s:
        assert any("0001_dark" in str(pr) for pr in s.verify())


def test_the_copied_analysis_group_is_what_write_analysis_group_writes(tmp_path, mk):
    p = tmp_path / "s.h5"
    _session(p, mk)
    with open_session(p, "a") as s:
        s.write_analysis("fit/P1", {"x": np.arange(5000.0), "n": np.arange(4)},
                         {"m": "dipole", "tau": [1.5, 2.5], "ok": True, "w": ["one", "two words"]},
                         sources=["0001_dark"], fingerprint="fp")
        meta = s._state.analyses["fit/P1"]
    with h5py.File(p, "r") as f, h5py.File(tmp_path / "ref.h5", "w", libver=h5meta.LIBVER) as ref:
        g = f["analysis/fit/P1"]
        r = ref.create_group("a")
        write_analysis_group(r, meta, {k: g[k][()] for k in meta.arrays_checksum})
        for obj in (r, *r.values()):  # (the consolidation's stamp does this to whatever it wrote)
            h5meta._fix_strings(obj)
        want = {k: v for k, v in r.attrs.items()}
        got = {k: v for k, v in g.attrs.items() if k != h5meta.DIGEST_ATTR}
        assert sorted(got) == sorted(want)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
        for k in r:
            assert (g[k].dtype, g[k].shape, g[k].chunks, g[k].compression) == \
                (r[k].dtype, r[k].shape, r[k].chunks, r[k].compression)
            np.testing.assert_array_equal(g[k][()], r[k][()])
            assert g[k].attrs["xxh3"] == r[k].attrs["xxh3"]


def _foreign_mark(path, where, name, value):
    """An attribute as the state does not have it (the steps' attributes read are named, a NX_class is not read),
    set on a header object with its digest made true again."""
    with h5py.File(path, "a") as f:
        obj = f[where]
        obj.attrs[name] = value
        obj.attrs[h5meta.DIGEST_ATTR] = h5meta.fixed_string(h5meta.object_digest(obj))[0]


MARKS = {"session/steps": ("mark", np.int64(7)), "session/samples/P1": ("NX_class", "NXnote"),
         "session/provenance": ("NX_class", "NXnote")}


def _marked(f, where):
    name, value = MARKS[where]
    return name in f[where].attrs and from_h5(f[where].attrs[name]) == value


def test_header_sections_the_state_has_as_stored_are_left_as_they_are(tmp_path, mk):
    p = tmp_path / "s.h5"
    _session(p, mk)
    for where, (name, value) in MARKS.items():
        _foreign_mark(p, where, name, value)
    with open_session(p, "a") as s:  # a fit-like close: nothing of the header changes
        s.write_analysis("fit/P1", {"x": np.arange(3.0)}, {}, sources=["0001_dark"], fingerprint="fp")
    assert digests_hold(p) == []
    with h5py.File(p, "r") as f:  # not rewritten from the state (which would drop the marks)
        assert all(_marked(f, w) for w in MARKS)
    with open_session(p, "a") as s:  # a step and a sample change: those sections are written from the state
        s.add_sample("P2", "phantom", note="second")
        s.finish_step("a")
    assert digests_hold(p) == []
    with h5py.File(p, "r") as f:
        assert not _marked(f, "session/steps") and not _marked(f, "session/samples/P1")
        assert _marked(f, "session/provenance")
    with open_session(p, "r") as s:
        assert s.verify() == []
        assert sorted(s.samples()) == ["P1", "P2"] and s.samples()["P2"]["note"] == "second"
        assert s._state.steps["a"].status == "done"


def test_a_damaged_header_section_is_not_restamped_over(tmp_path, mk):
    p = tmp_path / "s.h5"
    _session(p, mk)
    with h5py.File(p, "a") as f:  # a flipped attribute of a sample, its digest left as it was
        f["session/samples/P1"].attrs["kind"] = h5meta.fixed_string("flipped")[0]
    with open_session(p, "a") as s:
        s.write_analysis("fit/P1", {"x": np.arange(3.0)}, {}, sources=["0001_dark"], fingerprint="fp")
    # (before, the close rewrote the header from what it read, the flip with it, and stamped it as true)
    assert "/session/samples/P1" in digests_hold(p)
    with open_session(p, "r") as s:
        assert any("P1" in str(pr) for pr in s.verify())
