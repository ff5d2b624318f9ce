"""Make the scaling tables of the exact-transport PSF model (package data of labrig.analysis).

    python -m labrig.sim._make_psf_tables            # every shipped (g, n), both kinds (~1 h, 1 core)
    python -m labrig.sim._make_psf_tables --g 0.9 --n 1.4 --kind fit
    python -m labrig.sim._make_psf_tables --kind world --out /tmp/tables   # write elsewhere

One scaling run per (g, n) and kind (:func:`labrig.sim.montecarlo.halfspace_records`) at several reference
absorptions rho_ref = mua/musp, reduced by :func:`labrig.analysis.psf_mc.tabulate` and written to
``analysis/psf_tables/mc_g{g}_n{n}_{kind}.npz``. The two kinds are independent runs: "world" renders the
simulated rig's laser spot, "fit" is the model fits use, so a fit never sees the noise of the truth it is
compared with. Their master seeds (below) are used nowhere else. Prints the stated MC error per table.

The world's tables trace several times the fit's photons (``KIND_SCALE``): real data is exact transport, so the world's
own MC error is an artifact of the simulator that no likelihood should carry, and it is made small against the
fit table's (whose error is the model's genuine uncertainty, in the likelihood): at 5.3x the photons (phantoms, g 0.6) its
variance is a fifth of the fit table's, at 2.7x (skin, g 0.8) 0.37 of it (docs/physics.md, section 15).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from labrig.analysis.psf_mc import MCTable, table_name, tabulate
from labrig.sim.montecarlo import halfspace_records

#: (g, n) shipped: the phantoms (g 0.6, silicone n 1.41), skin (g 0.8, n 1.4), a forward-scattering 0.9
SHIPPED = {"fit": ((0.6, 1.41), (0.8, 1.4), (0.9, 1.4)), "world": ((0.6, 1.41), (0.8, 1.4))}
#: reference absorptions and photons at each (more photons where paths are short and cheap)
REFS = ((1e-3, 200_000), (1e-2, 800_000), (1e-1, 1_500_000), (1.0, 1_000_000))
#: master seeds: independent of each other and of every seed a fit or a capture uses
SEEDS = {"fit": 71_5001, "world": 71_5002}
#: photon budget relative to REFS per (kind, g, n): the fit's as shipped since issue 15 item 2; the world's
#: 5.3x the fit's for the phantoms (g 0.6) and 2.7x for skin (g 0.8: twice the cost per photon), so that the
#: world's error is small against the fit's (module notes)
KIND_SCALE = {("fit", 0.6, 1.41): 1.5, ("fit", 0.8, 1.4): 1.5, ("fit", 0.9, 1.4): 1.5,
              ("world", 0.6, 1.41): 8.0, ("world", 0.8, 1.4): 4.0}

OUT = Path(__file__).resolve().parent.parent / "analysis" / "psf_tables"


def make(g: float, n: float, kind: str, *, scale: float = 1.0, threads: int | None = 1) -> MCTable:
    runs = []
    for k, (rho, photons) in enumerate(REFS):
        t0 = time.perf_counter()
        seed = SEEDS[kind] * 16 + k
        budget = max(1000, int(photons * scale * KIND_SCALE.get((kind, g, n), 1.5)))
        rec = halfspace_records(g, n, rho, photons=budget, seed=seed, threads=threads)
        runs.append({"rho_ref": rho, "photons": rec.photons, "r": rec.r, "path": rec.path,
                     "sin2_out": rec.sin2_out, "scatterings": rec.scatterings, "weight": rec.weight})
        print(f"  g {g} n {n} {kind}: rho_ref {rho:g}, {rec.photons} photons, {time.perf_counter() - t0:.1f} s",
              flush=True)
    seeds = tuple(SEEDS[kind] * 16 + k for k in range(len(REFS)))
    return tabulate(runs, g, n, kind=kind, seeds=seeds)


def stated_error(tab: MCTable) -> str:
    """Relative MC standard error of the flux and camera tables per bin, at rho = 0.01 and 0.1, over
    r* in [0.1, 10] transport lengths (the range a profile's bins cover)."""
    centre = np.sqrt(tab.edges[1:] * tab.edges[:-1])
    sel = (centre >= 0.1) & (centre <= 10.0)
    parts = []
    for rho in (0.01, 0.1):
        i = int(np.argmin(np.abs(tab.u - np.log(rho))))
        for d in ("flux", "camera"):
            rel = np.sqrt(np.exp(tab.lnV[d][i, sel])) / np.exp(tab.lnD[d][i, sel])
            parts.append(f"rho {rho:g} {d}: median {np.median(rel):.3f}, max {rel.max():.3f} per bin")
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--g", type=float)
    ap.add_argument("--n", type=float)
    ap.add_argument("--kind", choices=("fit", "world"))
    ap.add_argument("--scale", type=float, default=1.0, help="photon budget factor [1]")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=OUT, help="folder to write the tables to [the package data]")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    jobs = [(g, n, k) for k, pairs in SHIPPED.items() for g, n in pairs]
    if a.g is not None or a.n is not None or a.kind is not None:
        jobs = [(a.g if a.g is not None else g, a.n if a.n is not None else n, k) for g, n, k in jobs
                if (a.kind is None or k == a.kind)]
        jobs = list(dict.fromkeys(jobs))
    for g, n, kind in jobs:
        tab = make(g, n, kind, scale=a.scale, threads=a.threads)
        path = a.out / table_name(g, n, kind)
        tab.save(path)
        print(f"{path.name}: {path.stat().st_size / 1e6:.2f} MB; {stated_error(tab)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
