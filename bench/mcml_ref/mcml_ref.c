/*
 * mcml_ref.c -- a plain, single-threaded C re-implementation of the MCML photon-packet algorithm for ONE
 * layer, written for labrig's benchmark from the published description (Wang, Jacques & Zheng 1995,
 * "MCML -- Monte Carlo modeling of light transport in multi-layered tissues", Comput. Methods Programs
 * Biomed. 47:131-146; and the MCML manual, Wang & Jacques 1992, ch. 3 "rules for photon propagation").
 * It is NOT the classic mcml.c: no code was copied from it (none was at hand); it stands in for it when
 * comparing throughput on the same machine. What it does, per photon packet:
 *
 *   launch   at (0,0,0) heading +z with weight 1 - Rsp, Rsp = ((n_above - n)/(n_above + n))^2;
 *   step     s = -ln(xi)/mu_t, xi in (0,1]; a step cut short by a boundary keeps its remainder
 *            (dimensionless, in units of mean free paths) for after the boundary;
 *   boundary distance along u to z = 0 (uz < 0) or z = d (uz > 0); on a hit: move there, compute the
 *            unpolarized Fresnel reflectance R (total internal reflection included) and reflect (uz -> -uz)
 *            when a uniform draw is <= R, else the packet leaves: its weight is scored in Rd (top) or Tt
 *            (bottom) and in the radial bin of its exit radius;
 *   interact move the full step, deposit w * mu_a/mu_t, draw cos(theta) from Henyey-Greenstein and
 *            psi = 2 pi xi, and turn the direction with MCML's update (special case |uz| ~ 1);
 *   roulette after every step, when w < 1e-4: survive with chance 0.1 and weight w / 0.1, else end.
 *
 * Differences from the classic program, on purpose: one layer only (indices n_above / n / n_below);
 * tallies are Rd, Tt, Tu (unscattered part of Tt), A, and R(r), T(r) only (no A(z), no angular bins);
 * radii beyond the grid are scored in the totals but in no radial bin (the classic program puts them in
 * the last bin); standard errors come from per-photon first and second moments; random numbers are
 * xoshiro256+ (Blackman & Vigna 2018; upper 53 bits to a double), seeded by splitmix64, the same
 * generator labrig's numba kernel uses, instead of the classic program's ran3 (Knuth's subtractive
 * generator as given in Numerical Recipes). Leaving out the absorption grid A(r, z), which the classic
 * program scores at every interaction, and its multi-layer bookkeeping makes this program's cost per
 * photon, if anything, lower than the classic one's: as a baseline it is the stricter of the two.
 *
 * Build:  cc -O2 -o mcml_ref mcml_ref.c -lm
 * Usage:  mcml_ref MUA MUS G N THICKNESS N_ABOVE N_BELOW PHOTONS SEED [NR DR]
 *         lengths in mm, coefficients in 1/mm; THICKNESS may be "inf" (semi-infinite).
 * Output: "key value" lines (photons, seconds (wall), cpu_seconds, Rsp, Rd, Rd_se, Tt, Tt_se, Tu, A,
 *         events per photon), then one line "Rr i r_mid R Rse T" per radial bin (reflectance, its
 *         standard error and transmittance per unit area, 1/mm^2).
 */

#define _POSIX_C_SOURCE 199309L /* clock_gettime */

#include <errno.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#define WEIGHT 1e-4            /* roulette threshold */
#define CHANCE 0.1             /* roulette survival chance */
#define COSZERO (1.0 - 1e-12)  /* |cos| above this is taken as 1 */
#define COS90D 1e-6            /* |cos| below this is taken as 0 (grazing) */
#define PI 3.14159265358979323846

/* ---- random numbers: xoshiro256+ ------------------------------------------------------------------ */

static uint64_t rs0, rs1, rs2, rs3;

static uint64_t splitmix_next(uint64_t *x)
{
    uint64_t z = (*x += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static void rng_seed(uint64_t seed)
{
    rs0 = splitmix_next(&seed);
    rs1 = splitmix_next(&seed);
    rs2 = splitmix_next(&seed);
    rs3 = splitmix_next(&seed);
}

/* uniform in [0, 1) */
static inline double rnd(void)
{
    uint64_t r = rs0 + rs3;
    uint64_t t = rs1 << 17;
    rs2 ^= rs0;
    rs3 ^= rs1;
    rs1 ^= rs2;
    rs0 ^= rs3;
    rs2 ^= t;
    rs3 = (rs3 << 45) | (rs3 >> 19);
    return (double)(r >> 11) * (1.0 / 9007199254740992.0);
}

/* ---- physics ------------------------------------------------------------------------------------- */

/* Unpolarized Fresnel reflectance from index n1 into n2 at incidence cosine ca1 >= 0; *ca2 gets the
 * cosine of the refracted ray. R = [sin^2(a1-a2)/sin^2(a1+a2) + tan^2(a1-a2)/tan^2(a1+a2)] / 2. */
static double fresnel(double n1, double n2, double ca1, double *ca2)
{
    if (n1 == n2) {
        *ca2 = ca1;
        return 0.0;
    }
    if (ca1 > COSZERO) {
        double q = (n1 - n2) / (n1 + n2);
        *ca2 = ca1;
        return q * q;
    }
    if (ca1 < COS90D) {
        *ca2 = 0.0;
        return 1.0;
    }
    double sa1 = sqrt(1.0 - ca1 * ca1);
    double sa2 = n1 * sa1 / n2;
    if (sa2 >= 1.0) {
        *ca2 = 0.0;
        return 1.0;
    }
    double c2 = sqrt(1.0 - sa2 * sa2);
    *ca2 = c2;
    double c_sum = ca1 * c2 - sa1 * sa2;   /* cos(a1 + a2) */
    double c_dif = ca1 * c2 + sa1 * sa2;   /* cos(a1 - a2) */
    double s_sum = sa1 * c2 + ca1 * sa2;   /* sin(a1 + a2) */
    double s_dif = sa1 * c2 - ca1 * sa2;   /* sin(a1 - a2) */
    /* sin^2(-)/sin^2(+) * (1 + cos^2(+)/cos^2(-)) / 2 */
    return 0.5 * s_dif * s_dif * (c_dif * c_dif + c_sum * c_sum) / (s_sum * s_sum * c_dif * c_dif);
}

/* Henyey-Greenstein deflection cosine by inversion of its cumulative distribution */
static double hg_cos(double g)
{
    double xi = rnd();
    if (g == 0.0)
        return 2.0 * xi - 1.0;
    double q = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi);
    double c = (1.0 + g * g - q * q) / (2.0 * g);
    if (c < -1.0)
        c = -1.0;
    else if (c > 1.0)
        c = 1.0;
    return c;
}

/* ---- driver -------------------------------------------------------------------------------------- */

static double arg_double(const char *s, const char *name)
{
    char *end;
    errno = 0;
    double v = strtod(s, &end);
    if (errno || end == s || *end) {
        fprintf(stderr, "mcml_ref: %s must be a number, got '%s'\n", name, s);
        exit(2);
    }
    return v;
}

int main(int argc, char **argv)
{
    if (argc != 10 && argc != 12) {
        fprintf(stderr, "usage: %s MUA MUS G N THICKNESS N_ABOVE N_BELOW PHOTONS SEED [NR DR]\n", argv[0]);
        return 2;
    }
    double mua = arg_double(argv[1], "MUA");
    double mus = arg_double(argv[2], "MUS");
    double g = arg_double(argv[3], "G");
    double n = arg_double(argv[4], "N");
    double d = arg_double(argv[5], "THICKNESS");
    double n_above = arg_double(argv[6], "N_ABOVE");
    double n_below = arg_double(argv[7], "N_BELOW");
    double photons_d = arg_double(argv[8], "PHOTONS");
    double seed_d = arg_double(argv[9], "SEED");
    long nr = 0;
    double dr = 0.0;
    if (argc == 12) {
        nr = (long)arg_double(argv[10], "NR");
        dr = arg_double(argv[11], "DR");
    }
    if (!(mua >= 0.0) || !(mus >= 0.0) || !(mua + mus > 0.0) || !(g > -1.0 && g < 1.0) || !(n >= 1.0) ||
        !(d > 0.0) || !(n_above >= 1.0) || !(n_below >= 1.0) || !(photons_d >= 1.0) || !(seed_d >= 0.0) ||
        nr < 0 || (nr > 0 && !(dr > 0.0))) {
        fprintf(stderr, "mcml_ref: need mua, mus >= 0 with mua + mus > 0, -1 < g < 1, n, n_above, n_below >= 1, "
                        "thickness > 0 (or inf), photons >= 1, seed >= 0, NR >= 0 and DR > 0\n");
        return 2;
    }
    long photons = (long)photons_d;
    double *rr = calloc((size_t)(nr > 0 ? 3 * nr : 1), sizeof(double));
    if (!rr) {
        fprintf(stderr, "mcml_ref: out of memory\n");
        return 1;
    }
    double *rr2 = rr + nr, *tr = rr + 2 * nr;
    rng_seed((uint64_t)seed_d);

    const double mut = mua + mus;
    const double absorb = mua / mut;
    double q0 = (n_above - n) / (n_above + n);
    const double rsp = q0 * q0;
    double rd = 0.0, rd2 = 0.0, tt = 0.0, tt2 = 0.0, tu = 0.0, ab = 0.0, events = 0.0;

    struct timespec t0, t1, c0, c1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &c0);
    for (long ip = 0; ip < photons; ip++) {
        double x = 0.0, y = 0.0, z = 0.0;
        double ux = 0.0, uy = 0.0, uz = 1.0;
        double w = 1.0 - rsp;
        double sleft = 0.0; /* rest of a step cut by a boundary, in mean free paths */
        int scattered = 0;
        for (;;) {
            double s;
            if (sleft == 0.0) {
                double xi;
                do
                    xi = rnd();
                while (xi <= 0.0);
                s = -log(xi) / mut;
            } else {
                s = sleft / mut;
                sleft = 0.0;
            }
            /* distance to the boundary ahead */
            double db;
            if (uz > 0.0)
                db = (d - z) / uz;
            else if (uz < 0.0)
                db = -z / uz;
            else
                db = INFINITY;
            if (s > db) {
                sleft = (s - db) * mut;
                x += db * ux;
                y += db * uy;
                int up = uz < 0.0;
                z = up ? 0.0 : d;
                double ca2;
                double r = fresnel(n, up ? n_above : n_below, fabs(uz), &ca2);
                if (rnd() <= r) {
                    uz = -uz; /* internal reflection */
                } else {
                    double rad = sqrt(x * x + y * y);
                    long ib = nr > 0 ? (long)(rad / dr) : 0;
                    if (up) {
                        rd += w;
                        rd2 += w * w;
                        if (ib < nr) {
                            rr[ib] += w;
                            rr2[ib] += w * w;
                        }
                    } else {
                        tt += w;
                        tt2 += w * w;
                        if (!scattered)
                            tu += w;
                        if (ib < nr)
                            tr[ib] += w;
                    }
                    break;
                }
            } else {
                x += s * ux;
                y += s * uy;
                z += s * uz;
                double dw = w * absorb;
                ab += dw;
                w -= dw;
                events += 1.0;
                /* spin */
                double cost = hg_cos(g);
                double sint = sqrt(1.0 - cost * cost);
                double psi = 2.0 * PI * rnd();
                double cosp = cos(psi);
                double sinp = psi < PI ? sqrt(1.0 - cosp * cosp) : -sqrt(1.0 - cosp * cosp);
                if (fabs(uz) > COSZERO) {
                    ux = sint * cosp;
                    uy = sint * sinp;
                    uz = uz >= 0.0 ? cost : -cost;
                } else {
                    double tmp = sqrt(1.0 - uz * uz);
                    double nux = sint * (ux * uz * cosp - uy * sinp) / tmp + ux * cost;
                    double nuy = sint * (uy * uz * cosp + ux * sinp) / tmp + uy * cost;
                    uz = -sint * cosp * tmp + uz * cost;
                    ux = nux;
                    uy = nuy;
                }
                scattered = 1;
            }
            if (w < WEIGHT) {
                if (w == 0.0)
                    break;
                if (rnd() <= CHANCE)
                    w /= CHANCE;
                else
                    break;
            }
        }
    }
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &c1);
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double sec = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    double cpu = (double)(c1.tv_sec - c0.tv_sec) + 1e-9 * (double)(c1.tv_nsec - c0.tv_nsec);

    double N = (double)photons;
    double mrd = rd / N, mtt = tt / N;
    printf("photons %ld\n", photons);
    printf("seconds %.9g\n", sec);
    printf("cpu_seconds %.9g\n", cpu);
    printf("Rsp %.17g\n", rsp);
    printf("Rd %.17g\n", mrd);
    printf("Rd_se %.17g\n", sqrt(fmax(rd2 / N - mrd * mrd, 0.0) / N));
    printf("Tt %.17g\n", mtt);
    printf("Tt_se %.17g\n", sqrt(fmax(tt2 / N - mtt * mtt, 0.0) / N));
    printf("Tu %.17g\n", tu / N);
    printf("A %.17g\n", ab / N);
    printf("events %.17g\n", events / N);
    for (long i = 0; i < nr; i++) {
        double area = PI * dr * dr * (double)(2 * i + 1); /* annulus [i dr, (i+1) dr) */
        double m = rr[i] / N;
        double se = sqrt(fmax(rr2[i] / N - m * m, 0.0) / N);
        printf("Rr %ld %.9g %.17g %.17g %.17g\n", i, (i + 0.5) * dr, m / area, se / area, tr[i] / N / area);
    }
    free(rr);
    return 0;
}
