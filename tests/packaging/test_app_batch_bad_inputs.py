"""The entry points added after the bad-input properties (labrig app, labrig batch): impossible numbers and
missing or damaged files end in a message naming the input, never a traceback, and the app starts no server."""

from __future__ import annotations

import pytest

from labrig.ui.cli import main


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0", "abc", "1e400", "11"])
@pytest.mark.parametrize("option", ["--pixel-mm", "--extinction", "--port"])
def test_app_refuses_impossible_numbers_before_serving(tmp_path, capsys, option, value):
    if option == "--extinction" and value == "0":
        value = "0.9"  # 0 is a perfect analyzer
    if option == "--port" and value in ("0", "11"):
        value = "70000"
    with pytest.raises(SystemExit) as e:
        main(["app", str(tmp_path / "none.png"), "--no-browser", option, value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err


def test_app_names_a_missing_or_damaged_input(tmp_path, capsys):
    assert main(["app", str(tmp_path / "none.png"), "--no-browser"]) == 1
    assert "none.png" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    assert main(["app", str(bad), "--no-browser"]) == 1
    err = capsys.readouterr().err
    assert "bad.png" in err and "Traceback" not in err


def test_translucency_extinction_is_a_ratio(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["translucency", "x.png", "-o", str(tmp_path / "o.png"), "--scale", "2", "--extinction", "nan"])
    assert e.value.code == 2 and "--extinction" in capsys.readouterr().err
