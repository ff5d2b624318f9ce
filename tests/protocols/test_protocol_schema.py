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


def test_a_stored_protocol_of_an_older_schema_reads_through_its_migration(monkeypatch):
    """The mechanism a later labrig uses when it renames a key: bump the schema, register the upgrade; a session's
    stored schema-1 protocol (no schema line) then still parses."""
    from labrig.protocols import _spec

    def rename(doc):  # a schema-1 -> 2 upgrade (here: it fills in a description)
        return {**doc, "protocol": {**doc["protocol"], "description": "migrated"}}

    monkeypatch.setattr(_spec, "PROTOCOL_SCHEMA", 2)
    monkeypatch.setitem(_spec.PROTOCOL_MIGRATIONS, 1, rename)
    spec = parse_protocol(BODY)  # schema 1 (no line): upgraded to 2 on reading
    assert [s.id for s in spec.steps] == ["d"] and spec.description == "migrated"
    assert parse_protocol("schema = 2\n" + BODY).description == ""  # already schema 2: not upgraded
    monkeypatch.delitem(_spec.PROTOCOL_MIGRATIONS, 1)
    with pytest.raises(KeyError):
        parse_protocol(BODY)  # a schema bump without its upgrade is a labrig bug, not a user error
