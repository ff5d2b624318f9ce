"""Checks on the files a command is about to write, made before any work starts.

A command never writes over one of its own inputs (compared as files, so a hard or symbolic link to the
input counts as the input), and never replaces an existing file unless the user said so (``--overwrite``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable

from labrig.errors import ConfigError


def same_file(a: str, b: str) -> bool:
    """True when paths ``a`` and ``b`` name one file (links followed); paths that do not exist yet are
    compared by their resolved location."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_outputs(outputs: Iterable[tuple[str, str]], inputs: Iterable[str], *, overwrite: bool,
                  need_folder: bool = True) -> None:
    """Refuse, before anything is computed, an output that is an input or that exists without ``overwrite``.

    Parameters
    ----------
    outputs : (path, option it came from) of every file the command will write.
    inputs : every file the command reads (images, session files, PSF files).
    overwrite : whether existing outputs (that are not inputs) may be replaced.
    need_folder : whether the outputs' folder must exist already (False: the command creates it).
    """
    ins = [i for i in inputs if i]
    for path, option in outputs:
        for src in ins:
            if same_file(path, src):
                raise ConfigError(f"{path} is also an input ({src}); write the result to another file",
                                  source=option)
        if os.path.isdir(path):
            raise ConfigError(f"{path} is a folder; give a file name", source=option)
        if os.path.exists(path) and not overwrite:
            raise ConfigError(f"{path} exists; choose another name or pass --overwrite to replace it",
                              source=option)
        parent = os.path.dirname(os.path.abspath(path))
        if need_folder and not os.path.isdir(parent):
            raise ConfigError(f"the folder {parent} does not exist; create it first", source=option)
