"""The shipped simulated rig wraps its USB laser in a LaserGuard with the session's cap, and closing the
rig (also through an exception) leaves the line dark."""

from __future__ import annotations

import pytest

from labrig.drivers.laser_guard import LaserGuard
from labrig.errors import LaserSafetyError
from labrig.rig import open_rig


@pytest.mark.parametrize("kind, cap", [("phantom", 5.0), ("subject", 1.0)])
def test_sim_rig_guards_the_cld101x_line_with_the_session_cap(kind, cap):
    with open_rig("sim", session_kind=kind) as rig:
        guard = rig.lasers["green"]
        assert isinstance(guard, LaserGuard) and guard.cap_mw == cap and guard.channels == ("G",)
        with pytest.raises(LaserSafetyError, match="exceeds the cap"):
            guard.set_power_mw(cap + 0.5)
        assert rig.world.laser("green").on is False


def test_exception_inside_an_open_rig_leaves_the_usb_laser_off():
    with pytest.raises(RuntimeError, match="step failed"):
        with open_rig("sim", session_kind="phantom") as rig:
            world = rig.world
            rig.lasers["green"].set_power_mw(2.0)
            rig.lasers["green"].on()
            assert world.laser("green").on is True
            raise RuntimeError("step failed")
    assert world.laser("green").on is False


def test_reopening_the_rig_binds_the_simulator_to_the_new_world():
    with open_rig("sim") as rig:
        first = rig.world
    with open_rig("sim") as rig:
        assert rig.world is not first
        rig.lasers["green"].set_power_mw(1.0)
        rig.lasers["green"].on()
        assert rig.world.laser("green").on is True  # the simulator writes into the world of this rig
        rig.lasers["green"].off()


def test_reopening_a_laser_leaves_no_stale_guard_in_the_exit_paths():
    # a reopened laser gets a new guard; the replaced one must leave the exit-path registry (a stale guard
    # over a closed driver would make all_lasers_off report lines it cannot reach)
    from labrig.drivers.laser_guard import all_lasers_off, open_guards

    before = set(map(id, open_guards()))
    with open_rig("sim") as rig:
        for _ in range(3):
            rig.reopen("laser_red")
        mine = [g for g in open_guards() if id(g) not in before]
        assert sorted(g.line for g in mine) == ["blue", "green", "red"]
        assert all_lasers_off() == []
        rig.lasers["red"].set_power_mw(1.0)  # the current guard works
    assert not [g for g in open_guards() if id(g) not in before]
