"""Build and run the C reference ``mcml_ref.c`` (a from-the-paper MCML re-implementation, see its header).

Used by ``bench/montecarlo.py`` and ``tests/montecarlo/test_mcml_reference.py``. The program is compiled
with the system C compiler (``$CC``, else ``cc``, ``gcc`` or ``clang``) at ``-O2`` and nothing else, as
the classic single-threaded MCML is usually built.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).with_name("mcml_ref.c")
CFLAGS = ("-O2",)


def find_compiler() -> str | None:
    """Path of a C compiler (``$CC`` first), or None when there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    return None


def build(workdir: Path, compiler: str | None = None) -> Path:
    """Compile ``mcml_ref.c`` into ``workdir``; returns the executable's path.

    Raises
    ------
    RuntimeError
        When no compiler is found or the compilation fails (with the compiler's message).
    """
    cc = compiler or find_compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC or install cc/gcc/clang)")
    exe = Path(workdir) / "mcml_ref"
    cmd = [cc, *CFLAGS, "-o", str(exe), str(SOURCE), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return exe


@dataclass(frozen=True)
class RefResult:
    """Tallies printed by the C reference (same meaning and units as :class:`labrig.sim.montecarlo.MCResult`)."""

    photons: int
    seconds: float
    cpu_seconds: float
    Rsp: float
    Rd: float
    Rd_se: float
    Tt: float
    Tt_se: float
    Tu: float
    A: float
    events: float
    r_mid: np.ndarray
    R_r: np.ndarray
    R_r_se: np.ndarray
    T_r: np.ndarray


def run(exe: Path, mua: float, mus: float, g: float, n: float, thickness: float, photons: int, seed: int, *,
        n_above: float = 1.0, n_below: float = 1.0, radial_bins: int = 0, dr: float = 0.0,
        timeout: float | None = None) -> RefResult:
    """Run the reference once: pencil beam on one layer (``thickness`` may be ``math.inf``).

    Raises
    ------
    RuntimeError
        When the program exits with an error (its message included).
    """
    d = "inf" if math.isinf(thickness) else repr(float(thickness))
    args = [str(exe), *(repr(float(v)) for v in (mua, mus, g, n)), d, repr(float(n_above)), repr(float(n_below)),
            str(int(photons)), str(int(seed))]
    if radial_bins:
        args += [str(int(radial_bins)), repr(float(dr))]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited with {proc.returncode}: {proc.stderr.strip()}")
    vals: dict[str, float] = {}
    rows: list[list[float]] = []
    for line in proc.stdout.splitlines():
        parts = line.split()
        if parts[0] == "Rr":
            rows.append([float(v) for v in parts[2:]])
        else:
            vals[parts[0]] = float(parts[1])
    tab = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return RefResult(photons=int(vals["photons"]), seconds=vals["seconds"], cpu_seconds=vals["cpu_seconds"],
                     Rsp=vals["Rsp"], Rd=vals["Rd"], Rd_se=vals["Rd_se"], Tt=vals["Tt"], Tt_se=vals["Tt_se"],
                     Tu=vals["Tu"], A=vals["A"], events=vals["events"], r_mid=tab[:, 0], R_r=tab[:, 1],
                     R_r_se=tab[:, 2], T_r=tab[:, 3])
