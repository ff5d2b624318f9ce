"""Creating a session and being interrupted before it exists leaves nothing behind: no SESSION.h5, no
SESSION.h5.creating.tmp, and the same path can be created afterwards."""

from __future__ import annotations

from unittest import mock

import pytest

import labrig.archive.store_hdf5 as store
from labrig.session import create_session

ARGS = dict(protocol="p", protocol_text="", operator="op", rig_toml="", steps=["a"])


@pytest.mark.parametrize("where", ["write_header", "replace_atomically"])
def test_ctrl_c_while_the_file_is_made_leaves_nothing(tmp_path, where):
    path = tmp_path / "s.h5"
    with mock.patch.object(store, where, side_effect=KeyboardInterrupt), pytest.raises(KeyboardInterrupt):
        create_session(path, **ARGS)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    s = create_session(path, **ARGS)  # the path is free again
    s.close()
    assert path.exists()
