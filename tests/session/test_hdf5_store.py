"""What only the HDF5 store has: its layout, the journal, damage detection, locking, consolidation."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from labrig.errors import ArchiveError
from labrig.session import COMPRESSIONS, MemorySession, create_session, open_session
from labrig.ui.cli import main


@pytest.fixture
def h5(tmp_path):
    hdr = dict(protocol="pair", protocol_text="p", operator="op", rig_toml="[rig]", steps=["a", "b"])
    return tmp_path / "s.h5", hdr


def _one(path, hdr, mk, **kw):
    s = create_session(path, **hdr, **kw)
    s.add_sample("P1", "phantom")
    s.begin_step("a")
    s.add_capture("dark", mk.frames(3, 10, 12), mk.per_frame(3), sample="P1", step="a", attrs={"k": 1})
    s.finish_step("a")
    s.write_analysis("fit/P1", {"x": np.arange(10.0)}, {"m": "dipole"}, sources=["0001_dark"], fingerprint="fp")
    return s


class _Decoded:
    """An h5py file whose attributes read as str (fixed-length UTF-8 strings come back as bytes)."""

    def __init__(self, path):
        self.f = h5py.File(path, "r")

    def __enter__(self):
        return _Node(self.f)

    def __exit__(self, *exc):
        self.f.close()


class _Node:
    def __init__(self, obj):
        self.obj = obj
        self.attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in obj.attrs.items()}

    def __getitem__(self, name):
        got = self.obj[name]
        return _Node(got) if isinstance(got, h5py.Group) else got


def test_layout_is_nexus_like(h5, mk):
    path, hdr = h5
    _one(path, hdr, mk).close()
    assert not path.with_name("s.h5.wal").exists()
    # strings are fixed-length UTF-8 (inside the checksummed object headers): h5py reads them as bytes
    with h5py.File(path, "r") as raw:
        assert h5py.check_string_dtype(raw.attrs.get_id("NX_class").dtype).length is not None
    with _Decoded(path) as f:
        assert f.attrs["NX_class"] == "NXroot" and f.attrs["format_version"] == 2
        assert f.attrs["labrig_version"] and f.attrs["created"].endswith("+00:00")
        s = f["session"]
        assert s.attrs["NX_class"] == "NXentry"
        assert (s.attrs["protocol"], s.attrs["operator"], s.attrs["status"], s.attrs["rig"]) == \
            ("pair", "op", "running", "[rig]")
        assert s["instrument"].attrs["NX_class"] == "NXinstrument"
        assert s["samples/P1"].attrs["NX_class"] == "NXsample"
        c = s["captures/0001_dark"]
        assert c.attrs["NX_class"] == "NXdata" and c.attrs["signal"] == "frames"
        d = c["frames"]
        assert d.dtype == np.uint16 and d.shape == (3, 10, 12) and d.chunks == (1, 10, 12)
        assert d.compression == "gzip" and d.shuffle
        assert c["per_frame/exposure_s"].shape == (3,)
        assert len(c.attrs["xxh3"]) == 32 and c["frames_xxh3"].shape == (3,)
        assert len(c["per_frame/exposure_s"].attrs["xxh3"]) == 32
        assert f["analysis/fit/P1"].attrs["NX_class"] == "NXprocess"


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_compressions_are_lossless(tmp_path, mk, compression):
    path = tmp_path / f"{compression}.h5"
    s = create_session(path, protocol="p", protocol_text="", operator="o", rig_toml="", steps=["a"],
                       compression=compression, workers=2)
    s.begin_step("a")
    big = mk.frames(3, 512, 1024, seed=3)  # >= 1 MiB per frame: the threaded path
    rgb = mk.frames(2, 20, 30, rgb=True)
    s.add_capture("big", big, mk.per_frame(3), sample=None, step="a")
    s.add_capture("rgb", rgb, mk.per_frame(2), sample=None, step="a")
    s.close()
    with open_session(path) as s:
        np.testing.assert_array_equal(s.captures(kind="big")[0].frames, big)
        np.testing.assert_array_equal(s.captures(kind="rgb")[0].frames, rgb)
        assert s.verify() == []
    with h5py.File(path, "r") as f:
        d = f["session/captures/0001_big/frames"]
        assert d.chunks == (1, 512, 1024)
        assert d.compression == {"gzip": "gzip", "lzf": "lzf", "scaleoffset": None, "none": None}[compression]


def test_verify_finds_changed_frames_and_metadata(h5, mk):
    path, hdr = h5
    _one(path, hdr, mk).close()
    assert main(["verify", str(path)]) == 0
    with h5py.File(path, "a") as f:
        d = f["session/captures/0001_dark/frames"]
        d[1, 2, 3] = d[1, 2, 3] ^ 1
        f["session/captures/0001_dark/per_frame/gain"][0] = 2.0
        pf = f["session/captures/0001_dark/per_frame"]
        del pf["timestamp"]
        pf["timestamp"] = np.arange(2.0)
        f["analysis/fit/P1/x"][0] = 5.0
    with open_session(path) as s:
        problems = s.verify()
        where = {p.where for p in problems}
    assert "frame(s) [1]" in next(p.message for p in problems if p.where.endswith("/frames"))
    assert where == {"/session/captures/0001_dark/frames", "/session/captures/0001_dark/per_frame/gain",
                     "/session/captures/0001_dark/per_frame/timestamp", "/analysis/fit/P1/x"}


def test_cli_verify_reports_damage_where(h5, mk, capsys):
    path, hdr = h5
    _one(path, hdr, mk).close()
    with h5py.File(path, "a") as f:
        f["session/captures/0001_dark/frames"][0, 0, 0] += 1
    assert main(["verify", str(path)]) == 1
    out = capsys.readouterr().out
    assert "/session/captures/0001_dark/frames: checksum mismatch" in out and "DAMAGED" in out


def test_cli_verify_truncated_or_garbage(h5, mk, capsys, tmp_path):
    path, hdr = h5
    _one(path, hdr, mk).close()
    data = path.read_bytes()
    bad = tmp_path / "cut.h5"
    bad.write_bytes(data[: len(data) // 2])
    assert main(["verify", str(bad)]) == 1
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all" * 100)
    assert main(["verify", str(junk)]) == 1
    assert main(["verify", str(tmp_path / "missing.h5")]) == 1
    assert capsys.readouterr().out.count("DAMAGED") == 3


def test_cli_inspect(h5, mk, capsys):
    import json

    path, hdr = h5
    s = _one(path, hdr, mk)
    s.set_calibration("polarizer", {"parallel_deg": 1.25, "crossed_deg": 91.25})
    s.close()
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    for text in ("protocol  pair", "status    running", "a        done", "P1", "0001_dark",
                 "0.01..0.03 s", "polarizer", "parallel_deg=1.25", "fit/P1", "from 0001_dark"):
        assert text in out, text
    assert main(["inspect", "--json", str(path)]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["captures"][0]["n_frames"] == 3 and js["analyses"]["fit/P1"]["arrays"] == {"x": [10]}


def test_journal_torn_tail_and_leftovers(h5, mk):
    path, hdr = h5
    s = _one(path, hdr, mk)
    s.begin_step("b")
    # simulate a kill: do not close; leave a torn journal line and an uncommitted part file
    journal = path.with_name("s.h5.wal") / "journal.jsonl"
    with open(journal, "ab") as fh:
        fh.write(b'{"op":"step","id":"b","stat')
    (path.with_name("s.h5.wal") / "parts" / "0002_dark.h5.tmp").write_bytes(b"half")
    s._store._release()  # the process is gone: its descriptors with it
    with open_session(path) as r:
        assert r.interrupted and r.current_step == "b" and r.verify() == []
        assert any("torn" in n for n in r.recovery_notes) and any("0002_dark" in n for n in r.recovery_notes)
    assert main(["verify", str(path)]) == 0
    with open_session(path, "a") as r:
        r.begin_step("b")
        r.add_capture("dark", mk.frames(1), mk.per_frame(1), sample=None, step="b")
        r.finish_step("b")
    with open_session(path) as r:
        assert not r.interrupted and [c.name for c in r.captures()] == ["0001_dark", "0002_dark"]
        assert r.verify() == [] and r.next_step is None


def test_damaged_journal_line_is_reported_and_blocks_writing(h5, mk):
    path, hdr = h5
    s = _one(path, hdr, mk)
    s.begin_step("b")
    s._store._release()
    journal = path.with_name("s.h5.wal") / "journal.jsonl"
    lines = journal.read_bytes().splitlines(keepends=True)
    lines[2] = lines[2].replace(b'"', b"'", 1)  # flip a byte inside a committed record
    journal.write_bytes(b"".join(lines))
    with open_session(path) as r:
        probs = r.verify()
        assert probs and "journal line 3 is damaged" in probs[0].message
    with pytest.raises(ArchiveError, match="damaged"):
        open_session(path, "a")
    assert main(["verify", str(path)]) == 1


def test_one_writer_at_a_time(h5, mk):
    path, hdr = h5
    s = create_session(path, **hdr)
    with pytest.raises(ArchiveError, match="another process"):
        open_session(path, "a")
    with open_session(path) as r:  # readers are welcome
        assert r.status == "running"
    s.close()
    with pytest.raises(ArchiveError, match="already exists"):
        create_session(path, **hdr)
    with pytest.raises(ArchiveError, match="no such session"):
        open_session(path.with_name("nope.h5"))


def test_stale_side_folder_after_consolidation_is_recognised(h5, mk, tmp_path):
    # a kill after the consolidated file replaced the old one but before the side folder was removed
    path, hdr = h5
    s = _one(path, hdr, mk)
    wal = path.with_name("s.h5.wal")
    keep = tmp_path / "keep"
    import shutil

    shutil.copytree(wal, keep)
    s.close()
    shutil.copytree(keep, wal)
    with open_session(path) as r:
        assert not r.interrupted and len(r.captures()) == 1 and r.verify() == []
    with open_session(path, "a") as r:
        assert len(r.captures()) == 1
    assert not wal.exists()


def test_memory_and_hdf5_agree(h5, mk):
    path, hdr = h5
    a, b = create_session(path, **hdr), MemorySession(**hdr)
    for s in (a, b):
        s.add_instrument("cam", {"model": "X", "serial": "1", "extra": {"fw": [1, 2]}})
        s.add_sample("P1", "phantom", concentration_pct=0.1, tags=["a", "b"])
        s.begin_step("a")
        s.add_capture("pp", mk.frames(2), mk.per_frame(2), sample="P1", step="a", attrs={"e": [0.1, 1]})
        s.set_calibration("polarizer", {"parallel_deg": 3.0, "ok": True})
    a.close()
    a = open_session(path)
    for get in (lambda s: s.samples(), lambda s: s.instruments(), lambda s: s.steps,
                lambda s: s.calibration("polarizer"), lambda s: [c.attrs for c in s.captures()],
                lambda s: [c.checksum for c in s.captures()],
                lambda s: [{k: v.tolist() for k, v in c.per_frame.items()} for c in s.captures()]):
        va, vb = get(a), get(b)
        if isinstance(va, list) and va and hasattr(va[0], "started"):
            va = [(r.id, r.status, r.attempts) for r in va]
            vb = [(r.id, r.status, r.attempts) for r in vb]
        assert va == vb
    a.close()
    b.close()


def test_memory_verify_detects_tampering(mk):
    s = MemorySession(protocol="p", protocol_text="", operator="o", rig_toml="", steps=["a"])
    s.begin_step("a")
    name = s.add_capture("dark", mk.frames(2), mk.per_frame(2), sample=None, step="a")
    assert s.verify() == []
    f = s._store._frames[name].copy()
    f[0, 0, 0] ^= 1
    s._store._frames[name] = f
    assert [p.where for p in s.verify()] == [f"/session/captures/{name}/frames"]


def test_format_1_is_refused_with_the_way_to_read_it(h5, mk):
    path, hdr = h5
    _one(path, hdr, mk).close()
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = np.int64(1)
    with pytest.raises(ArchiveError, match="labrig==0.1.0"):
        open_session(path)


def test_checksum_at_close(h5, mk, capsys):
    import xxhash

    path, hdr = h5
    f = mk.frames(3, 10, 12)
    expected = xxhash.xxh3_128(b"".join(xxhash.xxh3_128(x.tobytes()).digest() for x in f)).hexdigest()
    s = create_session(path, **hdr, checksum="close")
    s.begin_step("a")
    name = s.add_capture("dark", f, mk.per_frame(3), sample=None, step="a")
    assert s.capture(name).checksum is None and s.verify() == []
    s._store._release()  # killed before close
    assert main(["verify", str(path)]) == 0
    assert "without a checksum" in capsys.readouterr().out
    with open_session(path, "a") as r:  # resumed and closed: hashed while consolidating
        assert r.capture(name).checksum is None
    with open_session(path) as r:
        assert r.capture(name).checksum == expected and r.verify() == []
        np.testing.assert_array_equal(r.capture(name).frames, f)
    with pytest.raises(Exception, match="checksum"):
        create_session(path.with_name("x.h5"), **hdr, checksum="never")


def test_uncompressed_part_before_consolidation(h5, mk):
    """A capture committed uncompressed (the default) is read back from its raw part, as after a kill:
    frames (one and all), every per-frame type (NaN included), the digests; then damage to the part is
    named by verify, and a part without its trailer is refused by name."""
    path, hdr = h5
    f = mk.frames(4, 10, 12, rgb=True)
    pf = mk.per_frame(4) | {"laser_mw": [0.5, float("nan"), 0.0, 1.5], "laser_line": ["", "635", "", "450"]}
    s = create_session(path, **hdr)
    s.begin_step("a")
    name = s.add_capture("psf", f, pf, sample=None, step="a")
    part = path.with_name("s.h5.wal") / "parts" / f"{name}.frames"
    assert part.exists() and part.stat().st_size > f.nbytes
    s._store._release()  # killed before close
    with open_session(path) as r:
        c = r.capture(name)
        np.testing.assert_array_equal(c.frames, f)
        np.testing.assert_array_equal(c.frame(2), f[2])
        got = c.per_frame
        assert got["laser_line"].tolist() == pf["laser_line"] and got["black_level"].dtype == np.int64
        assert got["laser_on"].dtype == bool and np.isnan(got["laser_mw"][1])
        assert r.verify() == []
    raw = bytearray(part.read_bytes())
    raw[2 * 10 * 12 * 3 + 5] ^= 0xFF  # frame 1
    part.write_bytes(bytes(raw))
    with open_session(path) as r:
        problems = r.verify()
        assert len(problems) == 1 and "frame(s) [1]" in problems[0].message
    part.write_bytes(bytes(raw[:-3]))
    with open_session(path) as r:
        problems = r.verify()
        assert problems and "trailer" in problems[0].message and part.name in problems[0].message
    with pytest.raises(ArchiveError, match="no longer matches|trailer"):
        open_session(path, "a").close()
    assert part.exists()  # nothing captured is thrown away


def test_attribute_names_are_nexus_names_and_read_back_dotted(h5, mk):
    # punx (the NeXus validator) refuses attribute names with a dot; flattened keys are stored with "__"
    import re

    path, hdr = h5
    s = create_session(path, **hdr)
    s.add_instrument("analyzer", {"driver": "elliptec", "model": "ELL14", "serial": "1", "firmware": "1",
                                  "port": "sim://", "extra": {"address": "0", "pulses": 143360}})
    s.add_instrument("laser_red", {"driver": "obis", "model": "OBIS", "serial": "2", "firmware": "1",
                                   "port": "sim://", "extra": {"wavelength_nm": 637}})
    s.set_calibration("camera", {"noise": {"read_e": 2.0}})
    s.close()
    names = []
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: names.extend(o.attrs))
        names += list(f.attrs)
        nx = {k: f[f"session/instrument/{k}"].attrs["NX_class"] for k in ("analyzer", "laser_red")}
    assert all(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", n) for n in names), [n for n in names if "." in n]
    assert {k: v.decode() for k, v in nx.items()} == {"analyzer": "NXpositioner", "laser_red": "NXsource"}
    with open_session(path) as r:
        assert r.instruments()["analyzer"]["extra.pulses"] == 143360
        assert r.calibration("camera") == {"noise.read_e": 2.0}
