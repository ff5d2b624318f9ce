"""Compiled photon loops for :mod:`labrig.sim.montecarlo` (numba, ``cache=True``).

Private: call :func:`labrig.sim.montecarlo.simulate` instead. Every function here takes only float64/int64
scalars and float64/int64 arrays so that each compiles to a single signature (short compile, one cache file).
The kernels and the primitives they call (rng, Fresnel, scattering) stay in one file: numba's ``cache=True``
checks only the cached function's own source file, so a kernel would not be recompiled when a primitive in
another file changed (numba's documentation, "Notes on Caching", cache limitations).

Physics after Wang, Jacques & Zheng (1995), "MCML -- Monte Carlo modeling of light transport in
multi-layered tissues", Comput. Methods Programs Biomed. 47:131-146, and the MCML manual (Wang & Jacques
1992, "Monte Carlo Modeling of Light Transport in Multi-layered Tissues in Standard C"), cited below as
"MCML manual" with the topic of its chapter 3 ("rules for photon propagation"); equation numbers are
not quoted because no copy of the manual was at hand to check them.

Coordinates: z points down into the medium, the top surface is z = 0. Lengths in mm, coefficients in 1/mm.

Random numbers: xoshiro256+ (Blackman & Vigna 2018, "Scrambled linear pseudorandom number generators"),
one state per batch, initialised by splitmix64 from a seed the caller derives with
``numpy.random.SeedSequence``; a batch therefore gives the same photons whichever thread runs it, and
results depend only on the master seed and the batch layout, never on scheduling.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, uint64

WEIGHT_THRESHOLD = 1e-4  # roulette below this weight (MCML manual, roulette); phantom and scaling runs
ROULETTE_CHANCE = 0.1  # survival chance in roulette (MCML manual, roulette); phantom and scaling runs
RENORM_EVERY = 32  # layered runs: renormalize the direction every this many events (see _layered_batch)
COS_ZERO = 1.0 - 1.0e-12  # |cos| above this counts as 1 (MCML's COSZERO)
COS_90 = 1.0e-6  # |cos| below this counts as 0 (MCML's COS90D)

_SM_GAMMA = np.uint64(0x9E3779B97F4A7C15)  # splitmix64 constants (Steele, Lea & Flood 2014)
_SM_M1 = np.uint64(0xBF58476D1CE4E5B9)
_SM_M2 = np.uint64(0x94D049BB133111EB)
_TWO_M53 = 1.0 / 9007199254740992.0  # 2^-53

# Compiler flags of the layered loop and the pieces it shares. error_model="numpy": no Python
# ZeroDivisionError checks on float division (a division by zero would give inf/nan as in C; every
# divisor there is nonzero for validated layers); the phantom loops keep numba's default checks.
# fastmath: fused multiply-add, reciprocal instead of division, sign of zero ignored -- rounding-level
# changes only; "nnan"/"ninf" are left out on purpose: a semi-infinite layer's bottom boundary is math.inf.
_FAST = {"contract", "arcp", "nsz"}

# Record layout of one escaping photon: x, y, z (mm), ux, uy, uz (direction after refraction), weight, side.
REC_FIELDS = 8


@njit(cache=True, error_model="numpy")
def rng_init(seed):
    """xoshiro256+ state (4,) uint64 from an integer seed, filled by splitmix64 (Vigna's recommendation)."""
    st = np.empty(4, dtype=np.uint64)
    x = uint64(seed)
    for i in range(4):
        x = x + _SM_GAMMA
        z = x
        z = (z ^ (z >> uint64(30))) * _SM_M1
        z = (z ^ (z >> uint64(27))) * _SM_M2
        st[i] = z ^ (z >> uint64(31))
    return st


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def rnd(st):
    """Next uniform double in [0, 1) from xoshiro256+ (upper 53 bits of s0 + s3); advances ``st``."""
    s0 = st[0]
    s1 = st[1]
    s2 = st[2]
    s3 = st[3]
    r = s0 + s3
    t = s1 << uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = (s3 << uint64(45)) | (s3 >> uint64(19))
    st[0] = s0
    st[1] = s1
    st[2] = s2
    st[3] = s3
    return float(r >> uint64(11)) * _TWO_M53


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def fresnel(n1, n2, ca1):
    """Unpolarized Fresnel reflectance and transmitted-angle cosine.

    ``ca1`` is the cosine of the incidence angle (>= 0). Returns ``(R, ca2)``; ``R = 1`` on total internal
    reflection. Formula: R = 1/2 [sin^2(a1-a2)/sin^2(a1+a2) + tan^2(a1-a2)/tan^2(a1+a2)] (Fresnel equations,
    Hecht, Optics 4th ed. eqs. 4.42-4.43 averaged over polarizations; MCML manual, internal reflection).
    """
    if n1 == n2:
        return 0.0, ca1
    if ca1 > COS_ZERO:  # normal incidence: ((n1-n2)/(n1+n2))^2 (Hecht eq. 4.47)
        r = (n2 - n1) / (n2 + n1)
        return r * r, ca1
    if ca1 < COS_90:  # grazing incidence
        return 1.0, 0.0
    sa1 = math.sqrt(1.0 - ca1 * ca1)
    sa2 = n1 * sa1 / n2  # Snell's law
    if sa2 >= 1.0:  # total internal reflection
        return 1.0, 0.0
    ca2 = math.sqrt(1.0 - sa2 * sa2)
    cap = ca1 * ca2 - sa1 * sa2  # cos(a1 + a2)
    cam = ca1 * ca2 + sa1 * sa2  # cos(a1 - a2)
    sap = sa1 * ca2 + ca1 * sa2  # sin(a1 + a2)
    sam = sa1 * ca2 - ca1 * sa2  # sin(a1 - a2)
    r = 0.5 * sam * sam * (cam * cam + cap * cap) / (sap * sap * cam * cam)
    return r, ca2


@njit(cache=True, error_model="numpy")
def hg_cos(g, xi):
    """Sample cos(theta) from Henyey-Greenstein with anisotropy g (inverse CDF; MCML manual, scattering)."""
    if abs(g) < 1e-9:
        return 2.0 * xi - 1.0  # isotropic (MCML manual, scattering, g = 0)
    tmp = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi)
    c = (1.0 + g * g - tmp * tmp) / (2.0 * g)
    if c < -1.0:
        c = -1.0
    elif c > 1.0:
        c = 1.0
    return c


@njit(cache=True, error_model="numpy")
def hg_pdf(g, c):
    """Henyey-Greenstein phase function per steradian: (1-g^2) / (4 pi (1 + g^2 - 2 g c)^1.5) (HG 1941)."""
    d = 1.0 + g * g - 2.0 * g * c
    return (1.0 - g * g) / (4.0 * math.pi * d * math.sqrt(d))


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def azimuth(st):
    """``(cos psi, sin psi)`` for psi uniform in [0, 2 pi), without trigonometric calls; advances ``st``.

    A point (a, b) uniform in the unit disc has a uniform polar angle phi; psi = 2 phi is then uniform too,
    with cos psi = (a^2 - b^2) / (a^2 + b^2) and sin psi = 2ab / (a^2 + b^2) (von Neumann 1951, "Various
    techniques used in connection with random digits"). Costs 8/pi ~ 2.5 uniforms on average.
    """
    while True:
        a = 2.0 * rnd(st) - 1.0
        b = 2.0 * rnd(st) - 1.0
        q = a * a + b * b
        if 0.0 < q <= 1.0:
            inv = 1.0 / q
            return (a * a - b * b) * inv, 2.0 * a * b * inv


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def spin(ux, uy, uz, cost, cosp, sinp):
    """New direction after deflection by theta (cosine ``cost``) and azimuth psi (``cosp``, ``sinp``).

    MCML's update (MCML manual, scattering), special case |uz| ~ 1 included; the result is a unit vector
    up to round-off when (ux, uy, uz) is.
    """
    sint = math.sqrt(max(0.0, 1.0 - cost * cost))
    if abs(uz) > COS_ZERO:  # special case |uz| ~ 1 (MCML manual, scattering)
        return sint * cosp, sint * sinp, (cost if uz >= 0.0 else -cost)
    temp = math.sqrt(1.0 - uz * uz)
    f = sint / temp
    nx = f * (ux * uz * cosp - uy * sinp) + ux * cost
    ny = f * (uy * uz * cosp + ux * sinp) + uy * cost
    nz = -sint * cosp * temp + uz * cost
    return nx, ny, nz


@njit(cache=True, error_model="numpy")
def rotate(ux, uy, uz, cost, psi):
    """:func:`spin` by the azimuth angle ``psi`` (radians), renormalized to unit length."""
    nx, ny, nz = spin(ux, uy, uz, cost, math.cos(psi), math.sin(psi))
    # renormalize against round-off drift over thousands of scatterings
    inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
    return nx * inv, ny * inv, nz * inv


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _layered_batch(seed, n_photons, zb, mua, mus, gg, nn, n_top, n_bot, beam_sigma, r_edges, scal_row, rr_row,
                   tr_row, rec_rows, w_roulette, p_roulette, expected_exit):
    """Trace ``n_photons`` pencil-beam packets through a layer stack; returns the number of exit records.

    Russian roulette: a packet in layer i whose weight falls below ``w_roulette[i]`` survives with chance
    ``p_roulette`` and weight w / p_roulette, else ends (unbiased: E[w'] = w; MCML manual, roulette; MCML's own
    values are 1e-4 and 0.1). ``expected_exit`` (1) at a surface to the ambient medium with Fresnel reflectance 0 < R < 1: score the
    transmitted part w (1 - R) as escaping, then reflect the packet with chance R keeping weight w, else end it;
    its expected future is R times that of the reflected packet, as with all-or-none, which (0) scores w with
    chance 1 - R instead (MCML manual, boundary crossing). Same cost, lower variance when the reflected packet
    returns less than half its weight on average (the variance differs by R (1 - R) w (w - 2 E[V]), V the
    reflected packet's future score).

    ``scal_row`` (7,) receives sums over the batch's photons (weights in units of launched photons):
    ``(rd, rd2, tt, tt2, tu, ab, interactions)``: diffuse reflectance and its per-photon second moment, total
    transmittance (incl. unscattered) and its second moment, unscattered transmittance, absorbed weight,
    number of exit records written. ``rr_row[i]``/``tr_row[i]`` receive escaping weight with exit radius in
    [r_edges[i], r_edges[i+1]) for the top/bottom; ``rec_rows`` receives the first ``len(rec_rows)`` exits.
    """
    st = rng_init(seed)
    nl = mua.shape[0]
    nr = rr_row.shape[0]
    max_rec = rec_rows.shape[0]
    n_rec = 0
    r0 = (n_top - nn[0]) / (n_top + nn[0])
    rsp = r0 * r0  # specular reflectance, Fresnel at normal incidence (MCML manual, photon launch)
    rd = 0.0
    rd2 = 0.0
    tt = 0.0
    tt2 = 0.0
    tu = 0.0
    ab = 0.0
    events = 0.0
    for _ in range(n_photons):
        x = 0.0
        y = 0.0
        if beam_sigma > 0.0:
            # Gaussian beam: entry point ~ N(0, sigma^2) per axis (Box-Muller, Box & Muller 1958)
            rb = beam_sigma * math.sqrt(-2.0 * math.log(1.0 - rnd(st)))
            pb = 2.0 * math.pi * rnd(st)
            x = rb * math.cos(pb)
            y = rb * math.sin(pb)
        z = 0.0
        ux = 0.0
        uy = 0.0
        uz = 1.0
        w = 1.0 - rsp  # launch weight (MCML manual, photon launch)
        layer = 0
        s_left = 0.0  # remaining dimensionless step (MCML manual, step size)
        scattered = False
        w_r = 0.0
        w_t = 0.0
        alive = True
        new_layer = True
        n_ev = 0  # events since the last renormalization of the direction
        # per-layer constants, refreshed when the photon changes layer (initialised here for the compiler)
        mut = inv_mut = albedo = z_top = z_bot = g = hg_a = hg_b = hg_c = hg_d = hg_e = w_th = 0.0
        while alive:
            if new_layer:
                new_layer = False
                mut = mua[layer] + mus[layer]
                inv_mut = 1.0 / mut
                albedo = mus[layer] * inv_mut  # weight kept at an interaction, 1 - mu_a/mu_t
                w_th = w_roulette[layer]
                z_top = zb[layer]
                z_bot = zb[layer + 1]
                g = gg[layer]
                # Henyey-Greenstein inverse CDF cos = (1 + g^2 - ((1 - g^2)/(1 - g + 2 g xi))^2) / (2 g),
                # as cos = (hg_d - (hg_a / (hg_b + hg_c xi))^2) * hg_e (MCML manual, scattering; see hg_cos)
                hg_a = 1.0 - g * g
                hg_b = 1.0 - g
                hg_c = 2.0 * g
                hg_d = 1.0 + g * g
                hg_e = 0.5 / g if abs(g) >= 1e-9 else 0.0
            if s_left == 0.0:
                xi = rnd(st)
                while xi <= 0.0:
                    xi = rnd(st)
                s_left = -math.log(xi)  # step -ln(xi) / mu_t (MCML manual, step size)
            s = s_left * inv_mut
            # boundary test without a division: does the step end beyond the layer? (MCML manual, boundary)
            zn = z + s * uz
            if uz > 0.0:
                down = True
                hit = zn >= z_bot
            else:
                down = False
                hit = zn <= z_top and uz < 0.0
            if hit:
                if down:
                    db = (z_bot - z) / uz
                    z = z_bot
                    nxt = layer + 1
                else:
                    db = (z_top - z) / uz
                    z = z_top
                    nxt = layer - 1
                # hit a boundary: move there, keep the rest of the step (MCML manual, boundary crossing)
                x += db * ux
                y += db * uy
                s_left -= db * mut
                if s_left < 0.0:
                    s_left = 0.0
                n1 = nn[layer]
                if nxt < 0:
                    n2 = n_top
                elif nxt >= nl:
                    n2 = n_bot
                else:
                    n2 = nn[nxt]
                r, ca2 = fresnel(n1, n2, abs(uz))
                escaping = nxt < 0 or nxt >= nl
                split = expected_exit != 0 and escaping and 0.0 < r < 1.0
                w_in = w
                if split:
                    w = w * (1.0 - r)  # the transmitted part is scored; w_in goes on with chance r
                # internal reflection, all or none by a draw (MCML manual, boundary crossing); no draw is
                # needed when r is 0 (matched indices) or 1 (total internal reflection)
                if (not split) and (r >= 1.0 or (r > 0.0 and rnd(st) <= r)):
                    uz = -uz
                else:
                    if escaping:
                        # escapes into the ambient medium; direction after refraction (Snell's law)
                        ratio = n1 / n2
                        ex = ux * ratio
                        ey = uy * ratio
                        ez = ca2 if down else -ca2
                        ib = nr
                        if nr > 0:
                            rad = math.sqrt(x * x + y * y)
                            if r_edges[0] <= rad < r_edges[nr]:
                                ib = np.searchsorted(r_edges, rad, side="right") - 1
                        if nxt < 0:
                            w_r += w
                            if ib < nr:
                                rr_row[ib] += w
                            side = 1.0
                        else:
                            w_t += w
                            if not scattered:
                                tu += w
                            if ib < nr:
                                tr_row[ib] += w
                            side = -1.0
                        if n_rec < max_rec:
                            rec_rows[n_rec, 0] = x
                            rec_rows[n_rec, 1] = y
                            rec_rows[n_rec, 2] = z
                            rec_rows[n_rec, 3] = ex
                            rec_rows[n_rec, 4] = ey
                            rec_rows[n_rec, 5] = ez
                            rec_rows[n_rec, 6] = w
                            rec_rows[n_rec, 7] = side
                            n_rec += 1
                        alive = False
                        if split and rnd(st) <= r:
                            alive = True  # the reflected packet, with its weight before the split
                            w = w_in
                            uz = -uz
                    else:
                        ratio = n1 / n2  # refraction into the next layer (Snell's law)
                        ux *= ratio
                        uy *= ratio
                        uz = ca2 if down else -ca2
                        layer = nxt
                        new_layer = True
            else:
                x += s * ux
                y += s * uy
                z = zn
                s_left = 0.0
                w_kept = w * albedo
                ab += w - w_kept  # absorbed fraction mu_a/mu_t (MCML manual, absorption)
                events += 1.0
                w = w_kept
                xi = rnd(st)
                if hg_e == 0.0:
                    cost = 2.0 * xi - 1.0  # isotropic (MCML manual, scattering, g = 0)
                else:
                    q = hg_a / (hg_b + hg_c * xi)
                    cost = (hg_d - q * q) * hg_e
                    if cost < -1.0:
                        cost = -1.0
                    elif cost > 1.0:
                        cost = 1.0
                cosp, sinp = azimuth(st)
                ux, uy, uz = spin(ux, uy, uz, cost, cosp, sinp)
                # against round-off drift of |u|: one Newton step of 1/sqrt(n2) about 1, exact to
                # O((n2 - 1)^2), every RENORM_EVERY events (the drift per event is ~1e-16; this step lies on the
                # event loop's dependency chain, and doing it every event cost 16 % of the time per event)
                n_ev += 1
                if n_ev >= RENORM_EVERY:
                    n_ev = 0
                    c = 1.5 - 0.5 * (ux * ux + uy * uy + uz * uz)
                    ux *= c
                    uy *= c
                    uz *= c
                scattered = True
                if w < w_th:  # Russian roulette (MCML manual, roulette)
                    if w == 0.0:
                        alive = False
                    elif rnd(st) <= p_roulette:
                        w /= p_roulette
                    else:
                        alive = False
        rd += w_r
        rd2 += w_r * w_r
        tt += w_t
        tt2 += w_t * w_t
    scal_row[0] = rd
    scal_row[1] = rd2
    scal_row[2] = tt
    scal_row[3] = tt2
    scal_row[4] = tu
    scal_row[5] = ab
    scal_row[6] = events
    return n_rec


@njit(cache=True, parallel=True, error_model="numpy")
def run_layered(seeds, n_photons, zb, mua, mus, gg, nn, n_top, n_bot, beam_sigma, r_edges, scal, rr, tr, rec, nrec,
                w_roulette, p_roulette, expected_exit):
    """Run one batch per entry of ``seeds`` in parallel (prange); batch b writes only row b of the outputs.

    ``beam_sigma``: standard deviation (mm) of the entry point per axis, 0 for a pencil beam.
    ``w_roulette`` (nl,) float64, ``p_roulette`` float64, ``expected_exit`` int64: see :func:`_layered_batch`.
    Shapes: seeds (nb,) int64; r_edges (nr + 1,) increasing, mm (may be empty: no radial tally);
    scal (nb, 7) float64 <- (rd, rd2, tt, tt2, tu, ab, interactions); rr, tr (nb, nr);
    rec (nb, max_rec, REC_FIELDS); nrec (nb,) int64.
    """
    nb = seeds.shape[0]
    for b in prange(nb):
        nrec[b] = _layered_batch(seeds[b], n_photons, zb, mua, mus, gg, nn, n_top, n_bot, beam_sigma, r_edges,
                                 scal[b], rr[b], tr[b], rec[b], w_roulette, p_roulette, expected_exit)


# ------------------------------------------------------------------------------------------------------
# Numerical phantoms: a semi-infinite turbid block under a periodic height profile z = s(x) >= 0 (grooves
# along y), collimated oblique illumination, orthographic camera looking straight down (direction -z).
# Profile: knots xk (m,) from 0 to lx, depths sk (m,), sk[0] == sk[m-1]; piece j joins knots j and j+1.
# Outward normal of piece j (towards the air, z up is negative): (ds, -dx) / |(dx, ds)|.

HIT_EPS = 1e-12  # tolerance (mm) on piece ranges, so that a crossing exactly at a knot is not missed


@njit(cache=True)
def surface_hit(x, z, ux, uz, tmax, exiting, xk, sk, lx, smax):
    """First crossing of the ray (x, z) + t (ux, uz), 0 <= t <= tmax, with the periodic profile.

    ``exiting``: count only medium -> air crossings (the ray leaves z > s(x)); else only air -> medium.
    Counting crossings by direction makes a ray that starts on the surface and moves away from it never
    hit that surface again. Returns ``(t, piece)``, or ``(inf, -1)`` when there is none.
    """
    if exiting:
        zmin = z if uz >= 0.0 else z + uz * tmax
        if zmin > smax:
            return math.inf, -1  # the segment stays below the deepest cut
    else:
        if z <= 0.0 and uz <= 0.0:
            return math.inf, -1  # above the top plane and rising
    m = xk.shape[0]
    p = math.floor(x / lx)
    xl = x - p * lx
    j = np.searchsorted(xk, xl, side="right") - 1
    if j < 0:
        j = 0
    if j > m - 2:
        j = m - 2
    while True:
        x0 = xk[j] + p * lx
        x1 = xk[j + 1] + p * lx
        slope = (sk[j + 1] - sk[j]) / (xk[j + 1] - xk[j])
        f0 = z - (sk[j] + (x - x0) * slope)  # > 0 in the medium
        df = uz - ux * slope
        if ux > 0.0:
            ta = (x0 - HIT_EPS - x) / ux
            tb = (x1 + HIT_EPS - x) / ux
        elif ux < 0.0:
            ta = (x1 + HIT_EPS - x) / ux
            tb = (x0 - HIT_EPS - x) / ux
        else:
            ta = -math.inf
            tb = math.inf
        if (exiting and df < 0.0) or ((not exiting) and df > 0.0):
            t = -f0 / df
            if t < 0.0 and t > -1e-9:
                t = 0.0
            if t >= 0.0 and t >= ta and t <= tb and t <= tmax:
                return t, j
        if tb >= tmax or ux == 0.0:
            return math.inf, -1
        ze = z + uz * tb
        if exiting and uz > 0.0 and ze > smax:
            return math.inf, -1
        if (not exiting) and uz <= 0.0 and ze < 0.0:
            return math.inf, -1
        # guards against a crossing lost to round-off, which would otherwise march on for ever
        if exiting and uz < 0.0 and ze < -1e-9:
            return math.inf, -1
        if (not exiting) and uz > 0.0 and ze > smax + 1e-9:
            return math.inf, -1
        if ux > 0.0:
            j += 1
            if j > m - 2:
                j = 0
                p += 1
        else:
            j -= 1
            if j < 0:
                j = m - 2
                p -= 1


@njit(cache=True)
def _piece_normal(j, xk, sk):
    dx = xk[j + 1] - xk[j]
    ds = sk[j + 1] - sk[j]
    inv = 1.0 / math.sqrt(dx * dx + ds * ds)
    return ds * inv, -dx * inv  # (nx, nz), outward (towards the air)


@njit(cache=True)
def _pixel(x, y, lx, ly, pix, nx, ny):
    ix = int(math.floor((x - math.floor(x / lx) * lx) / pix))
    iy = int(math.floor((y - math.floor(y / ly) * ly) / pix))
    if ix >= nx:
        ix = nx - 1
    if iy >= ny:
        iy = ny - 1
    if ix < 0:
        ix = 0
    if iy < 0:
        iy = 0
    return ix, iy


@njit(cache=True)
def _phantom_batch(seed, n_photons, mua, mus, g, n_med, xk, sk, lx, ly, pix, bx, bz, grp, gux, guz, gfac,
                   cone_cos, nee, img_nee, img_cone, img_tail, scal_row):
    """Trace ``n_photons`` photons of a collimated beam with direction (bx, 0, bz) over the phantom.

    Images (ny, nx) receive per-steradian weight towards the camera: ``img_nee`` by next-event estimation at
    every scattering event, ``img_cone`` from photons escaping within ``cone_cos`` of the camera direction
    (divided by the cone's solid angle), ``img_tail`` the same for the photons the next-event estimate
    does not cover: those whose last event before escaping was not a scattering event followed by a
    straight flight out (a reflection, internal or in the air, or a re-entry came after it, or they
    never scattered). ``img_nee + img_tail`` is then an estimate of every path.
    Groups: ``grp[j]`` is the normal group of piece j; ``gux, guz`` the internal direction that refracts
    into the camera direction through that group's normal; ``gfac`` the Fresnel transmittance times the
    solid-angle factor of that refraction. ``scal_row`` (4,) receives
    (specular escaped, diffuse escaped, absorbed, number of scattering events).
    """
    st = rng_init(seed)
    ny = img_nee.shape[0]
    nx = img_nee.shape[1]
    ng = gux.shape[0]
    mut = mua + mus
    albedo = mus / mut
    smax = 0.0
    for i in range(sk.shape[0]):
        if sk[i] > smax:
            smax = sk[i]
    cone_sa = 2.0 * math.pi * (1.0 - cone_cos)  # solid angle of the acceptance cone
    spec = 0.0
    diff = 0.0
    absd = 0.0
    events = 0.0
    for _ in range(n_photons):
        # launch on the plane z = 0 (uniform irradiance per horizontal area), heading down
        x = rnd(st) * lx
        y = rnd(st) * ly
        z = 0.0
        ux = bx
        uy = 0.0
        uz = bz
        w = 1.0
        in_medium = False
        entered = False
        covered = False  # the path since the last scattering is one the next-event estimate accounts for
        alive = True
        s_left = 0.0
        while alive:
            if not in_medium:
                t, j = surface_hit(x, z, ux, uz, math.inf, False, xk, sk, lx, smax)
                if j < 0:
                    # leaves for good: analog camera tally if within the cone
                    if entered:
                        diff += w
                        if -uz >= cone_cos:
                            ix, iy = _pixel(x, y, lx, ly, pix, nx, ny)
                            img_cone[iy, ix] += w / cone_sa
                            if not covered:
                                img_tail[iy, ix] += w / cone_sa
                    else:
                        spec += w
                    alive = False
                    continue
                x += t * ux
                y += t * uy
                z += t * uz
                covered = False  # the light meets the surface again from the air
                nxn, nzn = _piece_normal(j, xk, sk)
                ci = -(ux * nxn + uz * nzn)  # cosine to the inward normal
                r, ct = fresnel(1.0, n_med, ci)
                if rnd(st) <= r:
                    d = ux * nxn + uz * nzn  # mirror about the surface (external reflection)
                    ux -= 2.0 * d * nxn
                    uz -= 2.0 * d * nzn
                else:
                    # refraction into the medium: u' = eta u + (eta ci - ct) n_out (vector Snell's law)
                    eta = 1.0 / n_med
                    ux = eta * ux + (eta * ci - ct) * nxn
                    uy = eta * uy
                    uz = eta * uz + (eta * ci - ct) * nzn
                    inv = 1.0 / math.sqrt(ux * ux + uy * uy + uz * uz)
                    ux *= inv
                    uy *= inv
                    uz *= inv
                    in_medium = True
                    entered = True
                    s_left = 0.0
                continue
            # in the medium
            if s_left == 0.0:
                xi = rnd(st)
                while xi <= 0.0:
                    xi = rnd(st)
                s_left = -math.log(xi)  # step size (MCML manual)
            s = s_left / mut
            t, j = surface_hit(x, z, ux, uz, s, True, xk, sk, lx, smax)
            if j >= 0:
                x += t * ux
                y += t * uy
                z += t * uz
                s_left -= t * mut
                if s_left < 0.0:
                    s_left = 0.0
                nxn, nzn = _piece_normal(j, xk, sk)
                ci = ux * nxn + uz * nzn
                r, ct = fresnel(n_med, 1.0, ci)
                if rnd(st) <= r:
                    ux -= 2.0 * ci * nxn  # internal reflection (incl. TIR), all or none
                    covered = False
                    uz -= 2.0 * ci * nzn
                else:
                    eta = n_med
                    ux = eta * ux + (ct - eta * ci) * nxn
                    uy = eta * uy
                    uz = eta * uz + (ct - eta * ci) * nzn
                    inv = 1.0 / math.sqrt(ux * ux + uy * uy + uz * uz)
                    ux *= inv
                    uy *= inv
                    uz *= inv
                    in_medium = False
                continue
            x += s * ux
            y += s * uy
            z += s * uz
            s_left = 0.0
            dw = w * (1.0 - albedo)  # absorption (MCML manual)
            events += 1.0
            absd += dw
            w -= dw
            if nee:
                # next-event estimate: scatter towards each normal group's camera-bound direction, reach the
                # surface unscattered (e^{-mu_t L}), cross it (Fresnel, solid angle), straight up to the camera
                for q in range(ng):
                    vx = gux[q]
                    vz = guz[q]
                    if z > smax and mut * (z - smax) / (-vz) > 30.0:
                        continue  # e^{-30}: negligible
                    tq, jq = surface_hit(x, z, vx, vz, math.inf, True, xk, sk, lx, smax)
                    if jq < 0 or grp[jq] != q:
                        continue
                    att = math.exp(-mut * tq)
                    if att < 1e-13:
                        continue
                    ph = hg_pdf(g, ux * vx + uz * vz)
                    ix, iy = _pixel(x + tq * vx, y, lx, ly, pix, nx, ny)
                    img_nee[iy, ix] += w * ph * att * gfac[q]
            covered = True
            cost = hg_cos(g, rnd(st))
            psi = 2.0 * math.pi * rnd(st)
            ux, uy, uz = rotate(ux, uy, uz, cost, psi)
            if w < WEIGHT_THRESHOLD:  # Russian roulette (MCML manual, roulette)
                if rnd(st) <= ROULETTE_CHANCE:
                    w /= ROULETTE_CHANCE
                else:
                    alive = False
    scal_row[0] = spec
    scal_row[1] = diff
    scal_row[2] = absd
    scal_row[3] = events


@njit(cache=True, parallel=True)
def run_phantom(seeds, n_photons, mua, mus, g, n_med, xk, sk, lx, ly, pix, bx, bz, grp, gux, guz, gfac, cone_cos,
                nee, img_nee, img_cone, img_tail, scal):
    """One batch per seed in parallel; batch b writes img_nee[b], img_cone[b], img_tail[b] (ny, nx), scal[b]."""
    for b in prange(seeds.shape[0]):
        _phantom_batch(seeds[b], n_photons, mua, mus, g, n_med, xk, sk, lx, ly, pix, bx, bz, grp, gux, guz,
                       gfac, cone_cos, nee, img_nee[b], img_cone[b], img_tail[b], scal[b])


# ------------------------------------------------------------------------------------------------------
# Scaling runs: one semi-infinite medium in units of the scattering length (mu_s = 1), every escaping
# photon recorded with what the scaling relations need (docs/physics.md, "Exact transport by scaling").

HALF_FIELDS = 5  # record of one escaping photon: exit radius, path length (both in 1/mu_s), sin^2 of the
# exit angle outside, scattering count, weight


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _halfspace_batch(seed, n_photons, g, n_med, mua, rec):
    """Trace ``n_photons`` pencil-beam packets into a half-space (mu_s = 1, Henyey-Greenstein ``g``, index
    ``n_med`` under air) with absorption ``mua`` (per scattering length) applied along the path as
    exp(-mua * length) (the microscopic Beer-Lambert weight of Alerstam et al. 2008, instead of MCML's
    albedo per event), so that a photon's weight depends on its path length only and reweights exactly to
    any other mua. Russian roulette as MCML (weight below WEIGHT_THRESHOLD: survive with ROULETTE_CHANCE,
    weight divided by it). Writes one row of ``rec`` (n_photons, HALF_FIELDS) per escaping photon:
    (r, L, sin^2 theta_out, scatterings, weight); returns the number of rows.
    """
    st = rng_init(seed)
    r0 = (1.0 - n_med) / (1.0 + n_med)
    w0 = 1.0 - r0 * r0  # launch weight: the specular part is not diffuse reflectance (MCML manual, launch)
    hg_a = 1.0 - g * g
    hg_b = 1.0 - g
    hg_c = 2.0 * g
    hg_d = 1.0 + g * g
    hg_e = 0.5 / g if abs(g) >= 1e-9 else 0.0
    n_rec = 0
    for _ in range(n_photons):
        x = 0.0
        y = 0.0
        z = 0.0
        ux = 0.0
        uy = 0.0
        uz = 1.0
        ell = 0.0
        k = 0.0
        m = w0  # roulette multiplier times the launch weight; the weight is m exp(-mua ell)
        s_left = 0.0
        alive = True
        while alive:
            if s_left == 0.0:
                xi = rnd(st)
                while xi <= 0.0:
                    xi = rnd(st)
                s_left = -math.log(xi)  # step in scattering lengths (MCML manual, step size)
            zn = z + s_left * uz
            if uz < 0.0 and zn <= 0.0:
                db = -z / uz
                x += db * ux
                y += db * uy
                z = 0.0
                ell += db
                s_left -= db
                if s_left < 0.0:
                    s_left = 0.0
                r, ca2 = fresnel(n_med, 1.0, -uz)
                if r >= 1.0 or (r > 0.0 and rnd(st) <= r):
                    uz = -uz  # internal reflection, all or none (MCML manual, boundary crossing)
                else:
                    if n_rec < rec.shape[0]:
                        rec[n_rec, 0] = math.sqrt(x * x + y * y)
                        rec[n_rec, 1] = ell
                        rec[n_rec, 2] = 1.0 - ca2 * ca2
                        rec[n_rec, 3] = k
                        rec[n_rec, 4] = m * math.exp(-mua * ell)
                        n_rec += 1
                    alive = False
                continue
            x += s_left * ux
            y += s_left * uy
            z = zn
            ell += s_left
            s_left = 0.0
            k += 1.0
            xi = rnd(st)
            if hg_e == 0.0:
                cost = 2.0 * xi - 1.0
            else:
                q = hg_a / (hg_b + hg_c * xi)
                cost = (hg_d - q * q) * hg_e
                if cost < -1.0:
                    cost = -1.0
                elif cost > 1.0:
                    cost = 1.0
            cosp, sinp = azimuth(st)
            ux, uy, uz = spin(ux, uy, uz, cost, cosp, sinp)
            c = 1.5 - 0.5 * (ux * ux + uy * uy + uz * uz)
            ux *= c
            uy *= c
            uz *= c
            if m * math.exp(-mua * ell) < WEIGHT_THRESHOLD:  # Russian roulette (MCML manual, roulette)
                if rnd(st) <= ROULETTE_CHANCE:
                    m /= ROULETTE_CHANCE
                else:
                    alive = False
    return n_rec


@njit(cache=True, parallel=True, error_model="numpy")
def run_halfspace(seeds, n_photons, g, n_med, mua, rec, nrec):
    """One :func:`_halfspace_batch` per seed in parallel; batch b writes rec[b] (n_photons, HALF_FIELDS)."""
    for b in prange(seeds.shape[0]):
        nrec[b] = _halfspace_batch(seeds[b], n_photons, g, n_med, mua, rec[b])
