"""The hemoglobin direction from pressure blanching: the difference of two captures' mean densities.

A clear glass slide (or a diascope) pressed on the skin pushes blood out of the superficial dermis and leaves
melanin where it is. In the density model (:mod:`labrig.analysis.density`, eq. 1; docs/physics.md §2)

    d(x) = c_M(x) b_M + c_H(x) b_H + c_S(x) (1, 1, 1),

so the region-mean density of the site before pressure minus the mean during it is

    Delta = <d>_before - <d>_blanched = <Delta c_H> b_H + delta (1, 1, 1),                        (1)

with delta the neutral part: the glass's own attenuation (measured on the white reference through the same
slide and subtracted here, ``glass``), the shading the flattening changes, an exposure drift. Region means
are compared, not registered pixels: the subject moves between the captures, and the mean over the same
patch of skin does not depend on where in the frame it lies (the mean melanin of the patch is the same in
both, whatever its texture).

Why the dermis blur does not turn it: the camera sees, per channel c, M_c = K_c * (s e^{-c_H b_H,c})
e^{-c_M b_M,c}, the hemoglobin before the subsurface blur K_c (dermis), melanin after it (epidermis). A change
of blood that is uniform over the region, c_H -> c_H - Delta, multiplies the blurred term by e^{Delta b_H,c}:
the blur of a constant is the constant. So every pixel's density in channel c changes by exactly
b_H,c Delta, and so does the mean: (1) holds with the true b_H, whatever the PSFs. A non-uniform change is
filtered per channel: to second order in the fluctuation xi of c_H about its mean (the cumulant expansion of
-ln <e^{-b xi}>),

    <D_c> = b_H,c <c_H> - (b_H,c^2 / 2) (1 - rho_c) var(c_H),                                   (2)

where rho_c = (integral of |H_c|^2 S) / (integral of S) is the share of the hemoglobin map's variance (power
spectrum S) that channel c's transfer H_c lets through (rho = 1: no blur, the term vanishes). A change of the
map's variance therefore adds -(b_H,c^2 / 2)(1 - rho_c) Delta var per channel, different in each channel (red
blurs most): the measured vector turns. Blanching that scales the map, c_H -> v c_H, has Delta var =
(1 - v^2) var(c_H): on the simulated skin (mean 0.2, log-normal sigma 0.6, v = 0.3) that term is at most about 4 %
of the first one and turns the vector by well under a degree (docs/hemoglobin_reference.md gives the measured
figure). Its cure is the same as for noise: a larger region, and a press that blanches evenly.

Everything here is arrays in, numbers out (no archive, no rig): :func:`region_density` gives a capture's mean
density over a region, with block means for the scatter; :func:`hemoglobin_reference` the direction, its
handle in the app's plane (the convention of docs/app.md) and its uncertainty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labrig.analysis.basis import DEFAULT_HEMOGLOBIN
from labrig.errors import InputError

__all__ = ["U1", "U2", "N111", "MIN_SNR", "FAR_FROM_DEFAULT_DEG", "RegionDensity", "HemoglobinReference",
           "region_density", "hemoglobin_reference", "plane_coordinates", "plane_angle_deg", "angle_deg"]

#: Orthonormal axes of the plane orthogonal to (1, 1, 1) (the paper's 2-D pigment space), and its normal: the
#: axes docs/app.md draws handles on.
U1 = np.array([1.0, -1.0, 0.0]) / math.sqrt(2.0)
U2 = np.array([1.0, 1.0, -2.0]) / math.sqrt(6.0)
N111 = np.ones(3) / math.sqrt(3.0)

#: Below this signal-to-noise ratio of the in-plane difference (its length over its largest standard deviation:
#: about 1/SNR radians of direction error, 11 degrees at 5) the difference is refused as noise.
MIN_SNR = 5.0
#: A direction farther than this from the published default is reported as far from physical.
FAR_FROM_DEFAULT_DEG = 20.0
#: Blocks per side of the grid whose block means give the scatter of the region means.
GRID = 6
#: A block needs this many pixels to count.
MIN_BLOCK_PIXELS = 16


def angle_deg(a: Any, b: Any) -> float:
    """The angle between two vectors, degrees (0..180)."""
    u, v = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def plane_coordinates(v: Any) -> tuple[float, float]:
    """The handle of a vector (docs/app.md): its unit direction's coordinates on (U1, U2). The handle maps back
    to the unit vector p1 U1 + p2 U2 + sqrt(1 - p1^2 - p2^2) N111 (positive shading component)."""
    u = np.asarray(v, dtype=np.float64)
    u = u / np.linalg.norm(u)
    return float(u @ U1), float(u @ U2)


def plane_angle_deg(v: Any) -> float:
    """The direction of a vector's projection on the plane orthogonal to (1, 1, 1), degrees from U1 towards
    U2; independent of any neutral part (alpha (1, 1, 1)) and of the vector's length."""
    a = np.asarray(v, dtype=np.float64)
    return math.degrees(math.atan2(float(a @ U2), float(a @ U1)))


@dataclass(frozen=True)
class RegionDensity:
    """A capture's mean density over a region and the block means that give its scatter.

    ``mean`` (3,) is the mean of d = -ln(diffuse / white) over the pixels used; ``blocks`` (GRID, GRID, 3)
    the means over a GRID x GRID grid of the region (NaN where a block holds fewer than
    :data:`MIN_BLOCK_PIXELS` of them); ``region`` the rows and columns (r0, r1, c0, c1) the grid spans."""

    mean: np.ndarray
    blocks: np.ndarray
    n_pixels: int
    region: tuple[int, int, int, int]
    name: str = ""

    def block_cov(self) -> np.ndarray:
        """Covariance (3, 3) of the region mean from the scatter of the block means (their variance over the
        number of blocks: the blocks are larger than the skin's texture, so roughly independent)."""
        b = self.blocks.reshape(-1, 3)
        b = b[np.all(np.isfinite(b), axis=1)]
        if len(b) < 4:
            return np.full((3, 3), np.nan)
        return np.cov(b.T) / len(b)


def region_density(diffuse: Any, *, valid: Any = None, weight: Any = None,
                   region: tuple[int, int, int, int] | None = None, white: Any = None,
                   name: str = "") -> RegionDensity:
    """The mean density of ``diffuse`` (H, W, 3, linear, white-normalized unless ``white`` is given) over
    ``region`` (rows r0..r1, columns c0..c1, end exclusive; default the whole frame), on the pixels where
    ``valid`` holds and the skin ``weight`` is 1 (the skin's core, as the ICA uses it; default all).

    Raises InputError naming ``name`` when the region holds too few usable pixels."""
    x = np.asarray(diffuse, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise InputError(f"{name or 'diffuse'}: a diffuse image must be (H, W, 3), got shape {x.shape}",
                         name=name or "diffuse")
    h, w = x.shape[:2]
    r0, r1, c0, c1 = (0, h, 0, w) if region is None else (int(v) for v in region)
    if not (0 <= r0 < r1 <= h and 0 <= c0 < c1 <= w):
        raise InputError(f"region {r0},{r1},{c0},{c1} lies outside the {h}x{w} (rows x columns) image of "
                         f"{name or 'the capture'}; give rows and columns inside it", name="region")
    if white is not None:
        x = x / np.asarray(white, dtype=np.float64)
    ok = np.all(np.isfinite(x) & (x > 0), axis=2)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if weight is not None:
        ok &= np.asarray(weight) >= 1.0
    inside = np.zeros((h, w), dtype=bool)
    inside[r0:r1, c0:c1] = True
    ok &= inside
    n = int(np.count_nonzero(ok))
    if n < GRID * GRID * MIN_BLOCK_PIXELS:
        raise InputError(f"{name or 'the capture'}: only {n} usable pixels in region {r0},{r1},{c0},{c1} (skin, "
                         f"unsaturated); give a larger region (--region) or a capture with more skin in view",
                         name="region")
    with np.errstate(divide="ignore", invalid="ignore"):
        d = -np.log(np.where(ok[..., None], x, 1.0))
    mean = d[ok].mean(axis=0)
    rows = np.linspace(r0, r1, GRID + 1).astype(int)
    cols = np.linspace(c0, c1, GRID + 1).astype(int)
    blocks = np.full((GRID, GRID, 3), np.nan)
    for i in range(GRID):
        for j in range(GRID):
            m = ok[rows[i]:rows[i + 1], cols[j]:cols[j + 1]]
            if np.count_nonzero(m) >= MIN_BLOCK_PIXELS:
                blocks[i, j] = d[rows[i]:rows[i + 1], cols[j]:cols[j + 1]][m].mean(axis=0)
    return RegionDensity(mean=mean, blocks=blocks, n_pixels=n, region=(r0, r1, c0, c1), name=name)


@dataclass(frozen=True)
class HemoglobinReference:
    """The hemoglobin direction from a blanching pair (see the module docstring).

    Attributes
    ----------
    hemoglobin : (3,) unit vector, RGB: Delta (eq. 1, the glass subtracted), normalized.
    handle : (p1, p2): its coordinates on the app's plane (docs/app.md); the handle maps back to ``hemoglobin``.
    plane_angle_deg : the direction of the in-plane part (degrees from U1 towards U2): what the measurement
        fixes whatever the neutral offset; the handle's radius depends on the glass subtraction.
    sigma_deg, plane_sigma_deg : the rms angle between the measured direction and the directions its uncertainty
        allows (3-D), and the standard deviation of the in-plane angle, from the scatter of the block means
        (texture, noise, uneven blanching).
    difference, difference_cov : Delta (3,) and its covariance (3, 3), density (nepers).
    glass : (3,) the glass density subtracted (None: none was).
    snr : the in-plane difference's length over its largest standard deviation.
    warnings : what the caller should show (far from physical, no glass reference, a tinted glass).
    """

    hemoglobin: np.ndarray
    handle: tuple[float, float]
    plane_angle_deg: float
    sigma_deg: float
    plane_sigma_deg: float
    difference: np.ndarray
    difference_cov: np.ndarray
    glass: np.ndarray | None
    snr: float
    n_pixels: tuple[int, int]
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def angle_to(self, v: Any) -> float:
        """3-D angle (degrees) between the measured direction and ``v``."""
        return angle_deg(self.hemoglobin, v)

    def plane_angle_to(self, v: Any) -> float:
        """Angle (degrees, 0..180) between the in-plane directions of the measurement and of ``v``."""
        a = (self.plane_angle_deg - plane_angle_deg(v) + 180.0) % 360.0 - 180.0
        return abs(a)

    def as_dict(self) -> dict[str, Any]:
        """Plain numbers (JSON): what the basis file and the app show."""
        return {"hemoglobin": [float(v) for v in self.hemoglobin], "handle": [float(v) for v in self.handle],
                "plane_angle_deg": self.plane_angle_deg, "sigma_deg": self.sigma_deg,
                "plane_sigma_deg": self.plane_sigma_deg, "difference": [float(v) for v in self.difference],
                "difference_sd": [float(v) for v in np.sqrt(np.diag(self.difference_cov))],
                "glass_density": None if self.glass is None else [float(v) for v in self.glass],
                "snr": self.snr, "n_pixels": list(self.n_pixels),
                "angle_to_default_deg": self.angle_to(DEFAULT_HEMOGLOBIN), "warnings": list(self.warnings)}


def _glass(glass: Any) -> tuple[np.ndarray | None, np.ndarray]:
    if glass is None:
        return None, np.zeros((3, 3))
    if isinstance(glass, RegionDensity):
        cov = glass.block_cov()
        return np.asarray(glass.mean, dtype=np.float64), np.where(np.isfinite(cov), cov, 0.0)
    g = np.broadcast_to(np.asarray(glass, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(g)):
        raise InputError(f"the glass density must be finite numbers (one, or R, G, B), got {glass!r}", name="glass")
    return g, np.zeros((3, 3))


def hemoglobin_reference(before: RegionDensity, blanched: RegionDensity, *, glass: Any = None,
                         min_snr: float = MIN_SNR, rng: int = 0, draws: int = 4000) -> HemoglobinReference:
    """The hemoglobin direction from the region densities of a site before and during pressure blanching.

    ``glass``: the slide's own density, a :class:`RegionDensity` of the white reference seen through it (its
    scatter counted in the uncertainty), one number or (R, G, B); None: nothing subtracted (then only the
    in-plane direction is meaningful, and a warning says so). The uncertainty comes from the scatter of the
    block differences (the same grid cell of both captures: the texture the move brings in or out, noise,
    uneven blanching), propagated to angles by ``draws`` seeded normal draws (``rng``).

    Raises InputError when the captures' grids differ, when the difference is below ``min_snr`` times its
    noise (nothing blanched, or the wrong captures), or when the blanched site is darker than before."""
    if before.blocks.shape != blanched.blocks.shape or before.region != blanched.region:
        raise InputError(f"the two captures were measured on different regions ({before.region} and "
                         f"{blanched.region}); measure both on one region", name="region")
    g, g_cov = _glass(glass)
    delta = before.mean - blanched.mean + (0.0 if g is None else g)
    diff = (before.blocks - blanched.blocks).reshape(-1, 3)
    diff = diff[np.all(np.isfinite(diff), axis=1)]
    if len(diff) < 4:
        raise InputError("fewer than 4 grid blocks hold skin in both captures; give a region where both show the "
                         "site (--region)", name="region")
    cov = np.cov(diff.T) / len(diff) + g_cov
    proj = np.stack([U1, U2])
    q = proj @ delta
    q_cov = proj @ cov @ proj.T
    sd = math.sqrt(max(float(np.max(np.linalg.eigvalsh(q_cov))), 1e-300))
    snr = float(np.hypot(*q)) / sd
    what = f"{before.name or 'before'} - {blanched.name or 'blanched'}"
    if not snr >= min_snr:
        raise InputError(
            f"the blanching difference ({what}: {np.array2string(delta, precision=4)} in density, in-plane "
            f"{float(np.hypot(*q)):.3g} +- {sd:.2g}, signal-to-noise {snr:.2g} < {min_snr:g}) is too small against "
            "the noise to give a direction: the skin did not blanch. Press the slide firmly enough that the skin "
            "under it turns pale, keep the site in view, and capture again (or give a region on the pressed "
            "skin with --region)", name="blanched")
    if float(q @ (proj @ DEFAULT_HEMOGLOBIN)) <= 0:  # in the plane: whatever the neutral offset
        raise InputError(f"the blanched capture has more blood than the one before ({what}: "
                         f"{np.array2string(delta, precision=4)} in density, its colour the opposite of blood's): "
                         "blanching removes blood and lightens the skin most in green and blue. Are the two captures "
                         "swapped?", name="blanched")
    b = delta / np.linalg.norm(delta)
    gen = np.random.default_rng(rng)
    samples = gen.multivariate_normal(delta, cov, size=draws, method="eigh")
    units = samples / np.linalg.norm(samples, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(units @ b, -1.0, 1.0)))
    sigma = float(np.sqrt(np.mean(ang ** 2)))
    plane = np.degrees(np.arctan2(samples @ U2, samples @ U1))
    pa = plane_angle_deg(delta)
    plane_sigma = float(np.sqrt(np.mean(((plane - pa + 180.0) % 360.0 - 180.0) ** 2)))
    warnings: list[str] = []
    if g is None:
        warnings.append("no glass reference: the slide's own density is not subtracted, so the neutral part of "
                        "the difference (along (1, 1, 1)) is biased and only the in-plane direction (the handle's "
                        "angle, not its radius) is reliable; capture the white reference through the same slide")
    elif float(np.hypot(*(proj @ g))) > 0.1 * max(float(abs(np.mean(g))), 1e-3) + 0.005:
        warnings.append(f"the glass is not neutral (density {np.array2string(g, precision=4)}): a tinted slide "
                        "changes the direction; it is subtracted as measured on the white reference")
    if np.any(b < -3 * np.sqrt(np.diag(cov)) / np.linalg.norm(delta)):
        warnings.append(f"the direction {np.array2string(b, precision=4)} has a negative component (more blood "
                        "would brighten a channel): unphysical; check the white reference and the glass")
    far = angle_deg(b, DEFAULT_HEMOGLOBIN)
    if far > FAR_FROM_DEFAULT_DEG:
        warnings.append(f"the direction is {far:.1f} deg from the published default hemoglobin vector (more than "
                        f"{FAR_FROM_DEFAULT_DEG:g}): far from physical; check that only blood changed (no cuff, no "
                        "light change, the same site)")
    return HemoglobinReference(hemoglobin=b, handle=plane_coordinates(b), plane_angle_deg=pa, sigma_deg=sigma,
                               plane_sigma_deg=plane_sigma, difference=delta, difference_cov=cov, glass=g, snr=snr,
                               n_pixels=(before.n_pixels, blanched.n_pixels), warnings=tuple(warnings))
