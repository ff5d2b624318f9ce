"""Protocol files carry an optional ``schema = N`` (labrig._toml.schema_version): none or 1 reads, a newer one
is refused naming both versions and the fix, a malformed one names its line."""

from __future__ import annotations

import pytest

from labrig.errors import ConfigError
from labrig.protocols._spec import PROTOCOL_SCHEMA, parse_protocol

BODY = '''
[protocol]
name = "t"

[[step]]
type = "dark"
id = "d"
exposure_s = [0.01]
frames = 1
'''


def test_no_schema_and_the_current_one_read_the_same():
    a = parse_protocol(BODY)
    b = parse_protocol(f"schema = {PROTOCOL_SCHEMA}\n" + BODY)
    assert [s.id for s in a.steps] == [s.id for s in b.steps] == ["d"]


def test_a_newer_schema_is_refused_with_both_versions():
    with pytest.raises(ConfigError, match=rf"schema {PROTOCOL_SCHEMA + 1}.*up to schema {PROTOCOL_SCHEMA}") as e:
        parse_protocol(f"schema = {PROTOCOL_SCHEMA + 1}\n" + BODY, "p.toml")
    assert "p.toml" in str(e.value) and "upgrade labrig" in str(e.value)


@pytest.mark.parametrize("bad", ["0", '"1"', "true", "1.5"])
def test_a_malformed_schema_names_its_line(bad):
    with pytest.raises(ConfigError, match="not a schema version") as e:
        parse_protocol("# a comment\n" + f"schema = {bad}\n" + BODY, "p.toml")
    assert ":2" in str(e.value)
