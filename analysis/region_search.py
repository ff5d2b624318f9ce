"""Where the pigment basis is estimated and how well: the automatic region search and the quality score.

Quality score (labrig's definition): ``score``, an estimate of the imprecision of the basis directions in
degrees (smaller is better), the root-sum-square of

(a) the bootstrap spread: RMS over resamples of the larger of the b_M and b_H direction changes. A
    resample draws 12 x 12 blocks of the region with replacement, within strata of 3 x 3 neighbouring
    blocks (a stratified block bootstrap): skin texture is correlated over neighbouring pixels, and
    resampling single pixels, as if each were independent, reads the spread of smooth skin too low;
    the strata keep differences between distant parts of the region out of (a), since (b) measures them;
(b) the split-half disagreement: half the RMS, over a top/bottom and a left/right split, of the angle
    between the two halves' estimates; for homogeneous skin about the error of the whole estimate, large
    where the region mixes skin that breaks the model (other chromophores, pigments that vary together);
(c) for ``plane="pca"`` only, the plane tilt that the out-of-plane variance could cause,
    ``lambda_3 / (lambda_2 |n . 1/sqrt 3|)`` radians (first-order eigenvector perturbation, as if all of
    ``lambda_3`` were shading; an upper estimate, since noise adds to ``lambda_3`` too).

How well the score tracks the real basis error is measured in docs/separation.md.

The region search (:func:`search_regions`) scores the skin's bounding box with the fast cumulant contrast;
if its split-half disagreement is within ``homogeneity`` times its single-pixel bootstrap spread the skin is
homogeneous and the box is used. Otherwise it scores the n x n tiles too (the single-pixel part of (a)
scaled to the final sample count, the block part not: more pixels of one texture add no independent
patches) and keeps the *largest* candidate whose score is within ``score_tolerance`` of the best (the
minimum over many noisy scores is biased low). The final basis is estimated there with the chosen contrast
and up to ``max_samples`` pixels (:func:`score_basis`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.analysis.ica import BasisEstimate, Trimmer, angle_deg, estimate_basis
from labrig.errors import InputError

__all__ = [
    "Region",
    "as_region",
    "candidate_regions",
    "SampleImage",
    "sample_trimmed",
    "Estimator",
    "bootstrap_deg",
    "split_half_deg",
    "search_regions",
    "ScoredBasis",
    "score_basis",
]


@dataclass(frozen=True)
class Region:
    """A rectangular analysis region: rows ``r0:r1``, columns ``c0:c1`` (pixels, end exclusive)."""

    r0: int
    r1: int
    c0: int
    c1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.r0, self.r1), slice(self.c0, self.c1)


def as_region(region: Any, shape: tuple[int, int]) -> Region:
    h, w = shape
    if isinstance(region, Region):
        r = region
    elif isinstance(region, tuple | list) and len(region) == 2 and all(isinstance(s, slice) for s in region):
        r0, r1, _ = region[0].indices(h)
        c0, c1, _ = region[1].indices(w)
        r = Region(r0, r1, c0, c1)
    elif isinstance(region, tuple | list) and len(region) == 4:
        r = Region(*(int(v) for v in region))
    else:
        raise InputError(f"unusable region {region!r}; give (row_slice, col_slice), (r0, r1, c0, c1) or a "
                         "Region", name="region")
    if not (0 <= r.r0 < r.r1 <= h and 0 <= r.c0 < r.c1 <= w):
        raise InputError(f"{r} lies outside the image of shape {shape}", name="region")
    return r


def candidate_regions(valid: np.ndarray, tiles: tuple[int, ...]) -> list[Region]:
    """The valid pixels' bounding box cut into n x n tiles for each n in ``tiles``."""
    rows = np.nonzero(valid.any(axis=1))[0]
    cols = np.nonzero(valid.any(axis=0))[0]
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    out = []
    for n in tiles:
        re = np.linspace(r0, r1, n + 1).round().astype(int)
        ce = np.linspace(c0, c1, n + 1).round().astype(int)
        for i in range(n):
            for j in range(n):
                if re[i + 1] > re[i] and ce[j + 1] > ce[j]:
                    out.append(Region(int(re[i]), int(re[i + 1]), int(ce[j]), int(ce[j + 1])))
    return out


class SampleImage:
    """A density image prepared for sampling: a pool of valid pixels in random order, gathered once.

    Every sample set of a region is the first ``n`` pool pixels inside it, so after one gather of the
    pool (and of each pool pixel's neighbours ``lag`` rows below and ``lag`` columns right) no sample
    touches the image again. The pool holds every valid pixel (shuffled) when there are at most
    ``pool_size``, else ``pool_size`` pixels drawn uniformly (with replacement) from the valid ones.
    """

    def __init__(self, d: np.ndarray, valid: np.ndarray, lag: int, pool_size: int,
                 rng: np.random.Generator) -> None:
        self.h, self.w = valid.shape
        self.valid = valid
        self.lag = lag
        self._counts: dict[Region, int] = {}
        flat = d.reshape(-1, 3)  # a view for C-contiguous input (a copy otherwise)
        vflat = valid.reshape(-1)
        total = int(np.count_nonzero(vflat))
        if total <= pool_size:
            lin = np.flatnonzero(vflat)
            lin = lin[rng.permutation(lin.size)]
        else:
            rows = np.nonzero(valid.any(axis=1))[0]
            r0, r1 = int(rows[0]), int(rows[-1]) + 1
            m = int(1.3 * pool_size * (r1 - r0) * self.w / total) + 64
            cand = rng.integers(r0 * self.w, r1 * self.w, m)
            lin = cand[vflat[cand]][:pool_size]
        rr, cc = np.divmod(lin, self.w)
        self.r, self.c = rr.astype(np.int32), cc.astype(np.int32)  # int32: faster region tests
        self.x = np.asarray(flat[lin], dtype=np.float64)
        self.diff: list[tuple[np.ndarray, np.ndarray]] = []  # (ok, difference) per direction
        if lag > 0:
            for dr, dc in ((lag, 0), (0, lag)):
                ok = (rr + dr < self.h) & (cc + dc < self.w)
                l2 = np.where(ok, lin + dr * self.w + dc, 0)
                ok &= vflat[l2]
                self.diff.append((ok, np.asarray(flat[l2], dtype=np.float64) - self.x))

    def count(self, reg: Region) -> int:
        """Number of valid pixels in ``reg`` (exact, from the mask)."""
        if reg not in self._counts:
            self._counts[reg] = int(np.count_nonzero(self.valid[reg.slices]))
        return self._counts[reg]

    def sample(self, reg: Region, n: int, nb: int = 0
               ) -> tuple[np.ndarray, np.ndarray | None, tuple[np.ndarray, np.ndarray | None] | None]:
        """Up to ``n`` valid densities of ``reg``, up to ``n`` differences with both pixels inside, and
        (``nb`` > 0) the block index of each (``reg`` cut into nb x nb blocks; a difference belongs to the
        block of its first pixel), for a block bootstrap."""
        inside = (self.r >= reg.r0) & (self.r < reg.r1) & (self.c >= reg.c0) & (self.c < reg.c1)
        idx = np.flatnonzero(inside)[:n]
        h, w = max(reg.r1 - reg.r0, 1), max(reg.c1 - reg.c0, 1)

        def ids(i: np.ndarray) -> np.ndarray:
            return ((self.r[i] - reg.r0) * nb // h) * nb + (self.c[i] - reg.c0) * nb // w

        if self.lag <= 0:
            return self.x[idx], None, (ids(idx), None) if nb > 0 else None
        # Pairs whose first pixel lies lag away from the region's far edges stay inside in both directions.
        inner = inside & (self.r < reg.r1 - self.lag) & (self.c < reg.c1 - self.lag)
        didx = [np.flatnonzero(inner & ok)[: n // 2] for ok, _ in self.diff]
        px = np.concatenate([dd[i] for i, (_, dd) in zip(didx, self.diff, strict=True)])
        return self.x[idx], px, (ids(idx), np.concatenate([ids(i) for i in didx])) if nb > 0 else None


def sample_trimmed(img: SampleImage, trim: Trimmer, reg: Region, n: int, nb: int
                    ) -> tuple[np.ndarray, np.ndarray | None, float, tuple[np.ndarray, np.ndarray | None, int] | None]:
    """:meth:`SampleImage.sample` without the outliers, the trimmed fraction, and (``nb`` > 0) the block index of
    every kept sample and difference for a block bootstrap (:meth:`SampleImage.sample`)."""
    xs, px, ids = img.sample(reg, n, nb)
    keep, keep_p = trim.masks(xs, px)
    blocks = None
    if ids is not None:
        bx, bp = ids
        blocks = (bx[keep], None if bp is None or keep_p is None else bp[keep_p], nb)
    return (xs[keep], None if px is None or keep_p is None else px[keep_p], 1.0 - float(keep.mean()),
            blocks)

@dataclass(frozen=True, eq=False)
class Estimator:
    """How a basis is estimated on one sample set (:func:`~labrig.analysis.ica.estimate_basis`): the
    skin-plane method and the noise it corrects for; the samples come trimmed already."""

    plane: str
    noise_cov: np.ndarray | None = None
    diff_noise_cov: np.ndarray | None = None

    def estimate(self, xs: np.ndarray, px: np.ndarray | None, contrast: str, *, theta0_deg: float | None = None,
                 diagnostics: bool = True) -> BasisEstimate:
        return estimate_basis(xs, plane=self.plane, contrast=contrast, plane_samples=px, theta0_deg=theta0_deg,
                              diagnostics=diagnostics, trim_sigma=None, noise_cov=self.noise_cov,
                              diff_noise_cov=self.diff_noise_cov)


def bootstrap_deg(x: np.ndarray, px: np.ndarray | None, est: BasisEstimate, estimator: Estimator, contrast: str,
                  *, n_boot: int, rng: np.random.Generator,
                  blocks: tuple[np.ndarray, np.ndarray | None, int] | None = None) -> float:
    """RMS over bootstrap resamples of the larger of the b_M and b_H direction changes (degrees).

    ``blocks`` = (block index of every sample, of every difference, blocks per side nb) makes it a
    stratified block bootstrap: each resample draws whole blocks with replacement (Kuensch, Ann. Statist.
    17:1217, 1989), so that texture correlated over neighbouring pixels is resampled as the unit it is, and
    draws them within strata of 3 x 3 neighbouring blocks, so that the spread does not also count
    differences between distant parts of the region (the split-half term of the score sees those).
    Without ``blocks``, samples are drawn singly.
    """
    spreads = []
    strata: list[np.ndarray] = []
    size = 0
    if blocks is not None:
        nb = blocks[2]
        occupied = np.unique(np.concatenate([b for b in blocks[:2] if b is not None]))
        stratum = (occupied // nb) // 3 * ((nb + 2) // 3) + (occupied % nb) // 3
        strata = [occupied[stratum == k] for k in np.unique(stratum)]
        size = int(occupied[-1]) + 1
    for _ in range(n_boot):
        if blocks is None:
            xb = x[rng.integers(0, x.shape[0], x.shape[0])]
            pb = None if px is None else px[rng.integers(0, px.shape[0], px.shape[0])]
        else:
            counts = np.zeros(size, dtype=np.intp)
            for members in strata:
                np.add.at(counts, members[rng.integers(0, members.size, members.size)], 1)
            xb = np.repeat(x, counts[blocks[0]], axis=0)
            pb = None if px is None or blocks[1] is None else np.repeat(px, counts[blocks[1]], axis=0)
        try:
            eb = estimator.estimate(xb, pb, contrast, theta0_deg=est.angle_deg, diagnostics=False)
        except InputError:
            spreads.append(90.0)
            continue
        spreads.append(max(angle_deg(eb.melanin, est.melanin), angle_deg(eb.hemoglobin, est.hemoglobin)))
    return float(np.sqrt(np.mean(np.square(spreads)))) if spreads else 0.0


def split_half_deg(img: SampleImage, reg: Region, n: int, estimator: Estimator, contrast: str, *,
                   theta0_deg: float, trim: Trimmer) -> float:
    """Split-half disagreement of the basis (degrees): halves top/bottom and left/right, estimated apart.

    Half the RMS over the two splits of the larger b_M / b_H angle between the halves' estimates: for a
    homogeneous region that is about the error of the whole region's estimate (each half has twice its
    variance); a region that mixes different skin (other mixing, dependent pigments) scores high.
    The halves' ICA angles are refined from the whole region's (``theta0_deg``, +-4 degrees).
    """
    rm, cm = (reg.r0 + reg.r1) // 2, (reg.c0 + reg.c1) // 2
    splits = ((Region(reg.r0, rm, reg.c0, reg.c1), Region(rm, reg.r1, reg.c0, reg.c1)),
              (Region(reg.r0, reg.r1, reg.c0, cm), Region(reg.r0, reg.r1, cm, reg.c1)))
    diffs = []
    for pair in splits:
        ests = []
        for half in pair:
            if half.r1 <= half.r0 or half.c1 <= half.c0 or img.count(half) < 100:
                break
            xs, px, _ = img.sample(half, n)
            xs, px, _ = trim(xs, px)
            try:
                ests.append(estimator.estimate(xs, px, contrast, theta0_deg=theta0_deg, diagnostics=False))
            except InputError:
                break
        if len(ests) == 2:
            diffs.append(max(angle_deg(ests[0].melanin, ests[1].melanin),
                             angle_deg(ests[0].hemoglobin, ests[1].hemoglobin)))
        else:
            diffs.append(90.0)  # a half without usable skin: the region cannot vouch for itself
    return 0.5 * float(np.sqrt(np.mean(np.square(diffs))))

def search_regions(img: SampleImage, trim: Trimmer, cands: list[Region], whole: Region, estimator: Estimator, *,
                   search_samples: int, max_samples: int, n_bootstrap: int, nb: int, homogeneity: float,
                   score_tolerance: float, rng: np.random.Generator) -> tuple[list[tuple[float, Region]], list[Region]]:
    """Rank the candidate regions by the score of the fast closed-form (cumulant) estimate (module notes).

    Returns the ranking, (score, region) pairs, and the chosen region as a list of one (empty if no
    candidate gave an estimate); a single candidate is returned unscored.
    """
    ranking: list[tuple[float, Region]] = []
    homogeneous = False
    if len(cands) <= 1:
        return ranking, cands
    for i, reg in enumerate(cands):
        if i == 1 and ranking and ranking[0][1] == whole and homogeneous:
            break  # the whole skin is homogeneous: no tile can do better than all of it
        xs, px, _, blocks = sample_trimmed(img, trim, reg, int(search_samples), nb)
        try:
            est = estimator.estimate(xs, px, "cumulant", diagnostics=False)
            boot = bootstrap_deg(xs, px, est, estimator, "cumulant", n_boot=min(int(n_bootstrap), 3), rng=rng)
            boot_blocks = boot if blocks is None else bootstrap_deg(
                xs, px, est, estimator, "cumulant", n_boot=min(int(n_bootstrap), 3), rng=rng, blocks=blocks)
        except InputError:
            continue
        split = split_half_deg(img, reg, int(search_samples) // 2, estimator, "cumulant", theta0_deg=est.angle_deg,
                               trim=trim)
        if i == 0:
            # Split halves and the bootstrap see the same noise at this sample size (split ~ boot for
            # homogeneous skin); a larger split or tilt means the region mixes different skin.
            homogeneous = bool(np.hypot(split, est.plane_tilt_deg) <= float(homogeneity) * boot)
        # The final estimate uses up to max_samples pixels: the single-pixel spread scales by
        # sqrt(n_search / n_final); what the block bootstrap adds (the texture's own spread) does not.
        n_final = min(img.count(reg), int(max_samples))
        texture = max(boot_blocks**2 - boot**2, 0.0)
        spread2 = boot**2 * xs.shape[0] / max(n_final, 1) + texture
        ranking.append((float(np.sqrt(spread2 + split**2 + est.plane_tilt_deg**2)), reg))
    if not ranking:
        return ranking, []
    # The largest region whose score is within score_tolerance of the best: the scores are noisy, and the
    # minimum over many small tiles is biased low (the best of many draws).
    best = min(r[0] for r in ranking)
    ok = [r[1] for r in ranking if r[0] <= float(score_tolerance) * best]
    return ranking, [max(ok, key=img.count)]


@dataclass(frozen=True)
class ScoredBasis:
    """The final basis estimate on the chosen region and its score (degrees; module notes)."""

    estimate: BasisEstimate
    bootstrap_deg: float
    split_half_deg: float
    score: float
    trimmed_fraction: float
    n_samples: int


def score_basis(img: SampleImage, trim: Trimmer, reg: Region, estimator: Estimator, contrast: str, *,
                max_samples: int, n_bootstrap: int, nb: int, rng: np.random.Generator) -> ScoredBasis:
    """Estimate the basis on ``reg`` from up to ``max_samples`` pixels with ``contrast``, and score it."""
    xs, px, trimmed, blocks = sample_trimmed(img, trim, reg, int(max_samples), nb)
    est = estimator.estimate(xs, px, contrast)
    boot = bootstrap_deg(xs, px, est, estimator, contrast, n_boot=int(n_bootstrap), rng=rng, blocks=blocks)
    split = split_half_deg(img, reg, int(max_samples) // 2, estimator, contrast, theta0_deg=est.angle_deg, trim=trim)
    score = float(np.sqrt(boot**2 + split**2 + est.plane_tilt_deg**2))
    return ScoredBasis(est, boot, split, score, trimmed, int(xs.shape[0]))
