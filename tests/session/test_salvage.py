"""A damaged, cut or missing side journal loses no committed capture (issue 13, item 1).

Each case kills a session (the process's descriptors dropped, nothing closed) after captures in three steps,
damages its journal, and checks: ``verify`` says DAMAGED and lists what is recoverable; opening to write
(``resume``) refuses, changes nothing and names ``labrig salvage``; the salvage recovers every committed
capture with its frames and checksum, marks the steps whose end is unknown failed, keeps the side folder
aside, and the session then verifies and resumes.
"""

from __future__ import annotations

import numpy as np
import pytest

from labrig.errors import ArchiveError
from labrig.session import create_session, open_session, salvage_session
from labrig.ui.cli import main

HDR = dict(protocol="p", protocol_text="p", operator="op", rig_toml="[rig]", steps=["a", "b", "c"])


def killed(path, mk, **kw):
    """A session killed during step c: a done (1 capture, an analysis), b done (2 captures, one laser), c
    running (1 capture). Returns {capture name: checksum}."""
    s = create_session(path, **HDR, **kw)
    s.add_sample("P1", "phantom")
    s.begin_step("a")
    s.add_capture("dark", mk.frames(2, 8, 10, seed=1), mk.per_frame(2), sample="P1", step="a")
    s.write_analysis("fit/P1", {"x": np.arange(5.0)}, {"m": "dipole"}, sources=["0001_dark"], fingerprint="fp")
    s.finish_step("a")
    s.begin_step("b")
    s.add_capture("pp", mk.frames(3, 8, 10, seed=2), mk.per_frame(3), sample="P1", step="b")
    laser = mk.per_frame(2) | {"laser_on": [True, True], "laser_mw": [2.0, 2.0], "laser_line": ["red"] * 2}
    s.add_capture("psf", mk.frames(2, 8, 10, seed=3), laser, sample="P1", step="b")
    s.set_calibration("laser_energy", {"mj": 2.0 * 0.01 + 2.0 * 0.02})
    s.finish_step("b")
    s.begin_step("c")
    s.add_capture("ps", mk.frames(1, 8, 10, seed=4), mk.per_frame(1), sample="P1", step="c")
    sums = {c.name: c.checksum for c in s.captures()}
    s._store._release()  # killed: the process and its descriptors are gone
    return sums


def journal(path):
    return path.with_name(path.name + ".wal") / "journal.jsonl"


def flip_first_line(path):
    j = journal(path)
    data = bytearray(j.read_bytes())
    data[5] ^= 0x20
    j.write_bytes(bytes(data))


def cut_mid_line(path):
    j = journal(path)
    lines = j.read_bytes().splitlines(keepends=True)
    j.write_bytes(b"".join(lines[:4]) + lines[4][:10])  # keeps the header, sample, step a; cuts a capture line


def cut_at_line(path):
    j = journal(path)
    j.write_bytes(b"".join(j.read_bytes().splitlines(keepends=True)[:3]))


def flip_middle_line(path):
    j = journal(path)
    lines = j.read_bytes().splitlines(keepends=True)
    k = next(i for i, ln in enumerate(lines) if b'"op":"step"' in ln and b'"done"' in ln and b'"b"' in ln)
    lines[k] = lines[k].replace(b'"done"', b'"dune"')
    j.write_bytes(b"".join(lines))


def delete(path):
    journal(path).unlink()


DAMAGE = {"flip-first-line": flip_first_line, "cut-mid-line": cut_mid_line, "cut-at-line": cut_at_line,
          "flip-middle-line": flip_middle_line, "deleted": delete}

OUTCOME = {"flip-first-line": ["done", "done", "failed"], "cut-mid-line": ["failed", "failed", "failed"],
           "cut-at-line": ["failed", "failed", "failed"], "flip-middle-line": ["done", "failed", "failed"],
           "deleted": ["failed", "failed", "failed"]}


@pytest.mark.parametrize("live", ["none", "gzip"])
@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_journal_keeps_every_committed_capture(tmp_path, mk, capsys, damage, live):
    path = tmp_path / "s.h5"
    sums = killed(path, mk, live_compression=live)
    DAMAGE[damage](path)
    wal = path.with_name("s.h5.wal")
    before = sorted(p.name for p in (wal / "parts").iterdir())

    assert main(["verify", str(path)]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "recoverable" in out and "labrig salvage" in out
    with open_session(path) as r:  # read-only: the salvaged view, every capture readable
        assert {c.name: c.checksum for c in r.captures(superseded=True)} == sums
    with pytest.raises(ArchiveError, match="labrig salvage"):
        open_session(path, "a")
    assert sorted(p.name for p in (wal / "parts").iterdir()) == before  # nothing was changed

    assert main(["salvage", str(path)]) == 0
    out = capsys.readouterr().out
    assert "salvaged" in out and "step c" in out
    assert not wal.exists() and len(list(tmp_path.glob("s.h5.wal-salvaged-*"))) == 1
    assert main(["verify", str(path)]) == 0
    with open_session(path) as r:
        got = {c.name: c.checksum for c in r.captures(superseded=True)}
        assert got == sums
        for c in r.captures(superseded=True):
            ref = mk.frames(c.n_frames, 8, 10, seed={"dark": 1, "pp": 2, "psf": 3, "ps": 4}[c.kind])
            assert np.array_equal(c.frames, ref)
        # a step stays done where its end survived in the journal; where only the lost part knew, it failed
        assert [s.status for s in r.steps] == OUTCOME[damage]
        assert r.status == "aborted" and "salvaged" in r.status_reason
        assert r.calibration("laser_energy")["mj"] >= 0.06 - 1e-12  # rebuilt from the laser frames at least
        assert r.analysis("fit/P1") is not None
    with open_session(path, "a") as r:  # and it resumes: step c again, its old capture superseded
        nxt = r.next_step
        r.begin_step(nxt)
        r.add_capture("ps", mk.frames(1, 8, 10, seed=5), mk.per_frame(1), sample="P1", step=nxt)
        r.finish_step(nxt)
    with open_session(path) as r:
        assert r.verify() == [] and set(sums) <= {c.name for c in r.captures(superseded=True)}


def test_salvage_recovers_the_analysis_from_its_part(tmp_path, mk):
    path = tmp_path / "s.h5"
    killed(path, mk)
    delete(path)
    salvage_session(path)
    with open_session(path) as r:
        arrays, attrs = r.analysis("fit/P1")
        assert np.array_equal(arrays["x"], np.arange(5.0)) and attrs["m"] == "dipole"


def test_a_damaged_part_is_reported_and_kept_not_deleted(tmp_path, mk, capsys):
    path = tmp_path / "s.h5"
    sums = killed(path, mk)
    delete(path)
    part = path.with_name("s.h5.wal") / "parts" / "0002_pp.frames"
    data = bytearray(part.read_bytes())
    data[3] ^= 0xFF  # a flipped bit in the frames
    part.write_bytes(bytes(data))
    assert main(["verify", str(path)]) == 1
    assert "0002_pp.frames" in capsys.readouterr().out
    plan = salvage_session(path)
    assert any("0002_pp.frames" in u and "damaged" in u for u in plan.unusable)
    with open_session(path) as r:
        assert {c.name for c in r.captures(superseded=True)} == set(sums) - {"0002_pp"}
    kept = next(tmp_path.glob("s.h5.wal-salvaged-*"))
    assert (kept / "parts" / "0002_pp.frames").read_bytes() == bytes(data)


def test_nothing_committed_means_nothing_to_salvage(tmp_path, mk):
    path = tmp_path / "s.h5"
    s = create_session(path, **HDR)
    s.begin_step("a")
    s._store._release()
    flip_first_line(path)
    with open_session(path, "a") as r:  # only a step record was lost: the side folder goes, nothing else
        assert any("committed nothing" in n for n in r.recovery_notes)
        assert r.captures() == []


def test_salvage_of_an_intact_session_refuses(tmp_path, mk):
    path = tmp_path / "s.h5"
    killed(path, mk)
    with pytest.raises(ArchiveError, match="nothing to salvage"):
        salvage_session(path)
    with open_session(path, "a") as r:  # an ordinary resume still works
        assert r.current_step == "c"


def test_a_part_written_but_never_journaled_is_the_kill_leftover(tmp_path, mk):
    # killed between renaming a capture's part into place and writing its journal line
    path = tmp_path / "s.h5"
    sums = killed(path, mk)
    from labrig.session import CaptureMeta

    with open_session(path) as r:
        nxt = r._state.next_seq
    s = create_session(tmp_path / "other.h5", **HDR)  # only to borrow a store that writes a part
    meta = CaptureMeta(name=f"{nxt:04d}_ps", seq=nxt, kind="ps", sample="P1", step="c", attrs={}, checksum="",
                        n_frames=1, frame_shape=[8, 10], per_frame_checksum={}, created="t", attempt=1)
    s._store.parts = path.with_name("s.h5.wal") / "parts"
    with open_session(path) as r:
        s._store.session_uuid, s._store.generation = r._store.session_uuid, r._store.generation
        s._store.journal_id = r._store.journal_id
    s._store.write_capture(meta, mk.frames(1, 8, 10), {})
    s._store._release()
    with open_session(path, "a") as r:
        assert {c.name: c.checksum for c in r.captures(superseded=True)} == sums
        assert any("never committed" in n for n in r.recovery_notes)


def test_a_deleted_part_is_a_clear_error_and_salvage_keeps_the_rest(tmp_path, mk, capsys):
    path = tmp_path / "s.h5"
    sums = killed(path, mk)
    (path.with_name("s.h5.wal") / "parts" / "0003_psf.frames").unlink()
    assert main(["verify", str(path)]) == 1
    assert "0003_psf" in capsys.readouterr().out
    with pytest.raises(ArchiveError, match="missing"):
        open_session(path, "a")
    plan = salvage_session(path)
    assert any("0003_psf" in u and "missing" in u for u in plan.unusable)
    with open_session(path) as r:
        assert {c.name: c.checksum for c in r.captures(superseded=True)} == \
            {k: v for k, v in sums.items() if k != "0003_psf"}
        assert r.verify() == []
