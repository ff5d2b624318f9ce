"""Line numbers for TOML files (tomllib gives none), so configuration errors can name the line to fix."""

from __future__ import annotations

import re
import tomllib
from typing import Any

from labrig.errors import ConfigError


class Lines:
    """Find the line of the n-th table header matching a pattern, or of a key inside a table."""

    def __init__(self, text: str) -> None:
        self.lines = text.splitlines()

    def nth(self, pattern: str, n: int = 0) -> int | None:
        rx = re.compile(pattern)
        seen = -1
        for i, line in enumerate(self.lines, 1):
            if rx.search(line.split("#", 1)[0]):
                seen += 1
                if seen == n:
                    return i
        return None

    def key_after(self, start: int | None, key: str) -> int | None:
        """Line of ``key = ...`` in the table starting at line ``start`` (the header line if absent)."""
        if start is None:
            return None
        rx = re.compile(rf"(^|[\s{{,]){re.escape(key)}\s*=")
        for i in range(start - 1, len(self.lines)):
            if i > start - 1 and self.lines[i].lstrip().startswith("["):
                break
            if rx.search(self.lines[i].split("#", 1)[0]):
                return i + 1
        return start

    def table(self, dotted: str) -> int | None:
        return self.nth(rf"^\s*\[+\s*{re.escape(dotted)}\s*\]+")


def unknown_key(table: dict[str, Any], allowed: Any, what: str, noun: str = "key") -> str | None:
    """The message for the first key of ``table`` not in ``allowed`` (with the nearest valid key), or None.

    >>> unknown_key({"descriptoin": "x"}, ("name", "description"), "[protocol]")
    "[protocol] has no key 'descriptoin'; did you mean 'description'? (its keys: description, name)"
    """
    import difflib

    extra = sorted(set(table) - set(allowed))
    if not extra:
        return None
    near = difflib.get_close_matches(extra[0], list(allowed), n=1, cutoff=0.6)
    hint = f"; did you mean {near[0]!r}?" if near else ";"
    return f"{what} has no {noun} {extra[0]!r}{hint} (its {noun}s: {', '.join(sorted(allowed))})"


def schema_version(doc: dict[str, Any], *, current: int, what: str, source: str, line: int | None = None) -> int:
    """The schema a file declares with ``schema = N`` at its top, before any table. A file without the key is
    schema 1 (every file written before the key existed); a schema newer than ``current`` is refused naming both
    versions and the fix; an older one is returned, for the caller to read the way that schema meant.

    >>> schema_version({}, current=1, what="rig file", source="r.toml")
    1
    """
    v = doc.get("schema", 1)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"schema = {v!r} is not a schema version (a whole number from 1); write the version "
                          f"the {what} was written for, or remove the line to read it as schema 1",
                          source=source, line=line)
    if v > current:
        from labrig import __version__

        raise ConfigError(f"this {what} is schema {v}, written for a newer labrig; labrig {__version__} reads "
                          f"{what}s up to schema {current}: upgrade labrig (pip install -U labrig), or rewrite "
                          f"the file for schema {current} and set schema = {current}", source=source, line=line)
    return v


def loads(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        m = re.search(r"line (\d+)", str(err))
        raise ConfigError(f"not valid TOML ({err}); fix the syntax", source=source,
                          line=int(m.group(1)) if m else None) from err


def shipped_names(package: str, folder: str) -> list[str]:
    """Names (without .toml) of the TOML files shipped in ``package``/``folder``."""
    from importlib import resources

    root = resources.files(package).joinpath(folder)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def read_text(path: Any, what: str) -> str:
    """A text file's content as str: UTF-8, with a byte-order mark (as Excel writes) removed; a binary file or
    one in another encoding is a ConfigError naming the file and where it stops being text."""
    from pathlib import Path

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read the {what} ({err.strerror}); give a readable path", source=str(p)) from None
    if b"\x00" in data[:65536]:
        raise ConfigError(f"is a binary file, not a {what} (text); check the path", source=str(p))
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise ConfigError(f"is not UTF-8 text (byte {err.start}: {data[err.start:err.start + 1]!r}); save the "
                          f"{what} as UTF-8", source=str(p), line=line) from None


def read_named(spec: Any, *, package: str, folder: str, what: str, option: str) -> tuple[str, str]:
    """(text, source) of a TOML file given by path, or by the name of one shipped in ``package``/``folder``."""
    from importlib import resources
    from pathlib import Path

    p = Path(spec)
    if p.suffix == ".toml" or p.is_file():
        if not p.is_file():
            raise ConfigError(f"no {what} file here; give a readable path or one of the shipped {what}s "
                              f"{shipped_names(package, folder)}", source=str(p))
        return read_text(p, f"{what} file"), str(p)
    res = resources.files(package).joinpath(folder).joinpath(f"{spec}.toml")
    if not res.is_file():
        raise ConfigError(f"no shipped {what} named {spec!r}: give a path to a {what} TOML file or one of "
                          f"{shipped_names(package, folder)}", source=option)
    return res.read_text(encoding="utf-8"), f"{package.replace('labrig.', '')}/{folder}/{spec}.toml"
