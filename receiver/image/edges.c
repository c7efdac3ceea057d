/* A lamp's edge points, line by line: see edges.py, which builds this file (receiver/native.py)
 * and documents the arguments, the chords and the edge model.
 * g: the lamp's region in every function, nl lines x nc across of a uint8 frame read in place
 * (byte strides for a line and an across step: either readout axis without a copy), each
 * value taken through a 256-level table (the JPEG's gamma undone, or the identity).
 *
 * edge_crossings: per edge i < n: line r[i], and in edges (5 x n): guess g, direction inw
 * (+1 / -1) toward the lamp, stretch st, |grad rho^2| gr, half chord room (NaN: one side cut
 * off); near_rim: the edge level for light that rises on right inside the rim (below);
 * body_cap (> 0): the edge level at most body_cap x the edge's contrast 3..9 px in; curved: the
 * level extrapolated to the rim along a parabola, not a line (edges.py says why for both).
 * Out (4 x n): x (NaN where there is no edge), plateau, background, contrast.
 * Returns 0; -1 if out of memory, -2 if a line is outside the region.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "../geometry/sampson.h"
#include "select.h"

typedef struct {
    const unsigned char *p;     /* the region's (line 0, across 0) */
    long line_stride, across_stride, nl, nc;
    const float *lut;
} Region;

typedef struct {                /* one line of a region */
    const unsigned char *p;
    long step;
    const float *lut;
} Line;

static Line line_of(const Region *g, long y)
{
    Line l = {g->p + y * g->line_stride, g->across_stride, g->lut};
    return l;
}

static float at(Line l, long c)
{
    return l.lut[l.p[c * l.step]];
}

/* Samples beside an edge at normal distances 3..15 px inside and 4..16 px outside: the plateau
 * and the background are the means of the first 7, their slopes from all 13. */
#define N_SIDE 13
#define N_MEAN 7
/* The level a candidate edge position must reach half of: 3, 4, 5 px further inside.  With
 * near_rim, where that is over NEAR_RIM_RATIO times the level 2, 3 px inside (just past the
 * blur), the latter: LED spots or a ring whose light reaches the rim lift the level 3..5 px in,
 * and the half-level then lies on their flank, 1-4 px inside the rim (ellipse.py says when a
 * fit is made again this way). */
#define N_EDGE 3
#define N_NEAR 2
static const double NEAR_RIM_RATIO = 1.25;
/* body_cap's plateau is sampled at its true depth, on the circle of the outline's local radius
 * (2 / |grad rho^2|) through the line, where that radius is at least this (px): on an oblique
 * line the stretch put "3..9 px in" at 2.8-7.4 px (computed: a 104 px disc, 0.7 of its
 * half-height), on an annulus' ramp that plateau was low, and the points near the caps landed
 * up to 0.3 px outside (luminaire eval job 288, 104 px: 0.58 -> 0.21 %; annulus renders at 80
 * and 100 px, worst 1.48 and 1.15 % -> 1.08 and 0.90 %).  On smaller lamps it was no better (60
 * px renders: the same; job 279, 51 px: 0.96 -> 1.22 %). */
static const double TRUE_DEPTH_MIN_RADIUS = 40.0;

/* A small lamp's plateau and edge level are sampled no deeper than this share of its half
 * chord: 3..9 px inside a 10-30 px disc is its centre, and a hotspot there put the half-level
 * high and the outline 10-30 % small. */
static const double SMALL_PLATEAU_SHARE = 0.3;
/* A lamp's rim slope k (per unit rho^2, relative to the contrast) and its glare slope kb (per
 * px, relative to the contrast) are clipped to these, and measured from this many lines at least. */
static const double MAX_RIM_SLOPE = 1.0;
static const double MAX_GLARE_SLOPE = 0.05;
static const long MIN_SLOPE_LINES = 10;
/* A hotspot curves a lamp's level upward away from its rim, and the slope over 3..15 px then
 * overstates the one at the rim: where the lamp's slope 9..15 px in is over CURVED_RIM_RATIO
 * times its slope 3..9 px in, k is the latter (edges.py says what it changed). */
static const double CURVED_RIM_RATIO = 2.0;
/* A lamp with a hotspot (body_ratio's median over HOTSPOT_BODY_RATIO: edge_lines' curved) curves
 * up all the way in, however gently: its level is taken to the rim along the parabola fitted over
 * the same span (3..15 px, or 3..9 px where k is taken there), with one curvature per lamp (the
 * median over lines, per unit rho^2 squared, relative to the contrast; clipped at MAX_RIM_BEND).
 * edges.py says what it changed. */
static const double HOTSPOT_BODY_RATIO = 1.8;
static const double MAX_RIM_BEND = 1.0;

static float sample(Line row, long nc, double x)
{
    long c = lrint(x);                      /* half to even (the default rounding), as numpy rint */
    return at(row, c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c));
}

static double clip(double v, double lo, double hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

int edge_crossings(const Region *g, long n, const long *r, const double *edges,
                   double min_contrast, long half_window, int near_rim, double body_cap, int curved,
                   double *out)
{
    long nl = g->nl, nc = g->nc;
    const double *guess = edges, *inw = edges + n, *st = edges + 2 * n, *gr = edges + 3 * n, *room = edges + 4 * n;
    double *x = out, *plateau = out + n, *background = out + 2 * n, *contrast = out + 3 * n;
    for (long i = 0; i < n; i++)
        if (r[i] < 0 || r[i] >= nl)
            return -2;
    double *inner = malloc(sizeof(double) * (size_t)(n * N_SIDE + 1));
    double *outer = malloc(sizeof(double) * (size_t)(n * N_SIDE + 1));
    double *ks = malloc(sizeof(double) * (size_t)(n + 1));
    double *kbs = malloc(sizeof(double) * (size_t)(n + 1));
    double *k_near = malloc(sizeof(double) * (size_t)(n + 1)), *k_far = malloc(sizeof(double) * (size_t)(n + 1));
    double *k_bend = malloc(sizeof(double) * (size_t)(n + 1)), *k_bend_near = malloc(sizeof(double) * (size_t)(n + 1));
    char *slope_line = malloc((size_t)n + 1);
    if (!inner || !outer || !ks || !kbs || !k_near || !k_far || !k_bend || !k_bend_near || !slope_line) {
        free(inner); free(outer); free(ks); free(kbs); free(k_near); free(k_far); free(k_bend); free(k_bend_near);
        free(slope_line);
        return -1;
    }
    long m = 0;
    for (long i = 0; i < n; i++) {
        Line row = line_of(g, r[i]);
        double step = inw[i] * st[i], p = 0.0, b = 0.0;
        for (int j = 0; j < N_SIDE; j++) {
            inner[i * N_SIDE + j] = sample(row, nc, guess[i] + step * (3 + j));
            outer[i * N_SIDE + j] = sample(row, nc, guess[i] - step * (4 + j));
        }
        for (int j = 0; j < N_MEAN; j++) {
            p += inner[i * N_SIDE + j];
            b += outer[i * N_SIDE + j];
        }
        p /= N_MEAN;
        b /= N_MEAN;
        if (room[i] > 0) {                  /* a small lamp: its plateau near the edge */
            double deepest = fmax(SMALL_PLATEAU_SHARE * room[i], 3.0), s = 0.0;
            int k = 0;
            if (3 + N_MEAN - 1 > deepest) {
                for (int j = 0; j < N_MEAN; j++)
                    if (3 + j <= deepest) {
                        s += inner[i * N_SIDE + j];
                        k++;
                    }
                p = s / k;
            }
        }
        plateau[i] = p;
        background[i] = b;
        contrast[i] = p - b;
        double far_out = guess[i] - 16.0 * step;
        slope_line[i] = 15.0 * st[i] < room[i] && far_out >= 0 && far_out <= nc - 1
                        && contrast[i] > min_contrast && gr[i] > 0;
        m += slope_line[i];
    }
    double k = 0.0, kb = 0.0, bend = 0.0, bend_centre = 9.0;
    if (m >= MIN_SLOPE_LINES) {
        long q = 0;
        for (long i = 0; i < n; i++) {
            if (!slope_line[i])
                continue;
            double si = 0.0, so = 0.0, sb = 0.0;
            for (int j = 0; j < N_SIDE; j++) {
                double t = (j - 6.0) / 182.0;          /* least-squares slope weights */
                si += inner[i * N_SIDE + j] * t;
                so += outer[i * N_SIDE + j] * t;
                /* and curvature: the orthogonal quadratic (j - 6)^2 - 14, sum of squares 2002 */
                sb += inner[i * N_SIDE + j] * ((j - 6.0) * (j - 6.0) - 14.0) / 2002.0;
            }
            double sn = 0.0, sf = 0.0, sbn = 0.0;
            for (int j = 0; j < 7; j++) {
                double t = (j - 3.0) / 28.0;           /* over 3..9 and 9..15 px; 3..9's curvature */
                sn += inner[i * N_SIDE + j] * t;
                sf += inner[i * N_SIDE + 6 + j] * t;
                sbn += inner[i * N_SIDE + j] * ((j - 3.0) * (j - 3.0) - 4.0) / 84.0;
            }
            ks[q] = si / (contrast[i] * gr[i]);
            kbs[q] = so / contrast[i];
            k_near[q] = sn / (contrast[i] * gr[i]);
            k_far[q] = sf / (contrast[i] * gr[i]);
            k_bend[q] = sb / (contrast[i] * gr[i] * gr[i]);
            k_bend_near[q] = sbn / (contrast[i] * gr[i] * gr[i]);
            q++;
        }
        k = median(ks, m);
        double kn = median(k_near, m), kf = median(k_far, m);
        int sharp = kn > 0 && kf > CURVED_RIM_RATIO * kn;
        if (sharp)
            k = kn;
        if (curved) {
            bend = clip(median(sharp ? k_bend_near : k_bend, m), -MAX_RIM_BEND, MAX_RIM_BEND);
            bend_centre = sharp ? 6.0 : 9.0;
        }
        k = clip(k, -MAX_RIM_SLOPE, MAX_RIM_SLOPE);
        kb = clip(median(kbs, m), -MAX_GLARE_SLOPE, MAX_GLARE_SLOPE);
    }
    for (long i = 0; i < n; i++) {
        Line row = line_of(g, r[i]);
        double deepest = isnan(room[i]) ? INFINITY : fmax(SMALL_PLATEAU_SHARE * room[i], 3.0);
        double weight[N_EDGE], count = 0.0, lever = 0.0, lever_bend = 0.0;
        long depth[N_EDGE];
        for (int j = 0; j < N_EDGE; j++) {
            double d = 3 + j;
            weight[j] = d <= deepest ? 1.0 : 0.0;
            count += weight[j];
            lever += d * weight[j];
            lever_bend += (d * d - 2.0 * bend_centre * d) * weight[j];   /* the parabola's rise from the rim */
            depth[j] = lrint(inw[i] * st[i] * d);
        }
        lever /= count;
        lever_bend /= count;
        double cap = INFINITY;
        if (body_cap > 0) {             /* of the full 3..9 px plateau, as body_ratio measures the rim */
            double full = 0.0, rad = gr[i] > 0 ? 2.0 / gr[i] : 0.0, h = rad / st[i];
            for (int j = 0; j < N_MEAN; j++) {
                double d = 3.0 + j, disc = h * h - 2.0 * rad * d + d * d;
                if (rad >= TRUE_DEPTH_MIN_RADIUS)       /* d px deep on the circle, else the chord's middle */
                    full += sample(row, nc, guess[i] + inw[i] * (disc > 0 ? h - sqrt(disc) : h));
                else
                    full += inner[i * N_SIDE + j];
            }
            cap = body_cap * (full / N_MEAN - background[i]);
        }
        double bg0 = background[i] - 7.0 * kb * contrast[i];
        double below = (lever * k + lever_bend * bend * gr[i]) * gr[i] * contrast[i] + bg0;
        long near[N_NEAR] = {0};
        double below_near = 0.0;
        if (near_rim) {
            for (int j = 0; j < N_NEAR; j++)
                near[j] = lrint(inw[i] * st[i] * (2 + j));
            below_near = 2.5 * k * gr[i] * contrast[i] + bg0;      /* 2.5: their mean depth */
        }
        long toward = (long)inw[i];
        long first = lrint(guess[i]) - toward * (half_window + 1);
        double h_out = 0.0;
        int ok_out = 0;
        x[i] = NAN;
        for (long s = 0; s < 2 * half_window + 3; s++) {      /* outside -> inside */
            long pos = first + toward * s;
            double level = 0.0;
            for (int j = 0; j < N_EDGE; j++) {
                long c = pos + depth[j];
                level += at(row, c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c)) * (weight[j] / count);
            }
            level -= below;
            if (near_rim) {
                double level_near = 0.0;
                for (int j = 0; j < N_NEAR; j++) {
                    long c = pos + near[j];
                    level_near += at(row, c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c)) / N_NEAR;
                }
                level_near -= below_near;
                if (level > NEAR_RIM_RATIO * level_near && level_near > min_contrast)
                    level = level_near;
            }
            if (level > cap)
                level = cap;
            double h = at(row, pos < 0 ? 0 : (pos > nc - 1 ? nc - 1 : pos)) - bg0 - 0.5 * level;
            int ok = level > min_contrast && pos >= 0 && pos <= nc - 1;
            if (s > 0 && h_out < 0 && h >= 0 && ok_out && ok) {
                x[i] = (double)(pos - toward) + inw[i] * h_out / (h_out - h);
                break;
            }
            h_out = h;
            ok_out = ok;
        }
    }
    free(inner); free(outer); free(ks); free(kbs); free(k_near); free(k_far); free(k_bend); free(k_bend_near);
    free(slope_line);
    return 0;
}

/* ------------------------------------------------------------------ chords */

static double mean_of(Line row, long nc, long lo, long hi)   /* row[lo..hi], clipped */
{
    double s = 0.0;
    for (long j = lo; j <= hi; j++)
        s += at(row, j < 0 ? 0 : (j > nc - 1 ? nc - 1 : j));
    return s / (double)(hi - lo + 1);
}

/* Where line y meets the conic q (across, line coordinates): lo <= hi, NaN where it misses. */
static void chord(const double *q, double y, double *lo, double *hi)
{
    double a = q[0], b = 2.0 * (q[1] * y + q[2]), c = q[4] * y * y + 2.0 * q[5] * y + q[8];
    double disc = b * b - 4.0 * a * c;
    double root = disc > 0 ? sqrt(disc) : NAN;
    double u = (-b - root) / (2.0 * a), v = (-b + root) / (2.0 * a);
    *lo = fmin(u, v);
    *hi = fmax(u, v);
    if (isnan(root))
        *lo = *hi = NAN;
}

/* The first dark pixel (< near) on either side of column c: left = -1, right = nc if none. */
static void ends(Line row, long nc, long c, double near, long *left, long *right)
{
    long j;
    for (j = c - 1; j >= 0 && !(at(row, j) < near); j--)
        ;
    *left = j;
    for (j = c + 1; j < nc && !(at(row, j) < near); j++)
        ;
    *right = j;
}

/* A line's rim level over the background: 3..9 px inside its chord ends, never past c; 0
 * where its lit chord is under MIN_CHORD_SHARE of the blob's (a core's chord). */
static const double MIN_CHORD_SHARE = 0.7;

static double rim_of(Line row, long nc, long c, long left, long right, double bg,
                     const double *blob_q, double y)
{
    double lv = 0.0, rv = 0.0;
    for (long j = 3; j <= 9; j++) {
        long cl = left + j < c ? left + j : c, cr = right - j > c ? right - j : c;
        lv += at(row, cl < 0 ? 0 : (cl > nc - 1 ? nc - 1 : cl));
        rv += at(row, cr < 0 ? 0 : (cr > nc - 1 ? nc - 1 : cr));
    }
    lv /= 7.0;
    rv /= 7.0;
    double rim = (left < 0 ? rv : (right >= nc ? lv : 0.5 * (lv + rv))) - bg;
    if (blob_q) {
        double lo, hi;
        chord(blob_q, y, &lo, &hi);
        long l = left > -1 ? left : -1, r = right < nc ? right : nc;
        if ((double)(r - l - 1) < MIN_CHORD_SHARE * (hi - lo))
            rim = 0.0;
    }
    return rim;
}

/* A row's guess is where it falls within FIRST_PASS_FRACTION of its centre level of the
 * background, or within RIM_FRACTION of its rim level if that is lower (why: ellipse.py, "The
 * first pass's rule"). */
static const double FIRST_PASS_FRACTION = 0.05;
static const double RIM_FRACTION = 0.3;

/* The first pass's chords: lines ceil(lmin)..floor(lmax) (within the region) every step-th,
 * searched outward from column round(centre_x).  Out: rows_out and out (4 x nl: guess left,
 * guess right, rim, threshold) of the lines kept; returns how many, or -1 if out of memory. */
long first_pass_chords(const Region *g, double lmin, double lmax, long step,
                       double centre_x, double min_contrast, const double *blob_q, long *rows_out, double *out)
{
    long nl = g->nl, nc = g->nc;
    double *gl = out, *gr = out + nl, *rim_out = out + 2 * nl, *threshold_out = out + 3 * nl;
    long c = lrint(centre_x);
    c = c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c);
    long k = nc < 3 ? nc : 3, m = 0;
    double *border = malloc(sizeof(double) * (size_t)(2 * k * nl + 1));
    if (!border)
        return -1;
    /* the border of the lines searched: every step-th (each border pixel is a cache miss on a
     * frame fresh from the camera, and a sparse search needs no denser background) */
    for (long i = 0; i < nl; i += step) {
        Line row = line_of(g, i);
        for (long j = 0; j < k; j++) {
            border[m++] = at(row, j);
            border[m++] = at(row, nc - k + j);
        }
    }
    double bg = m ? median(border, m) : NAN;
    free(border);
    long first = (long)ceil(lmin), last = (long)floor(lmax), n = 0;
    first = first < 0 ? 0 : first;
    last = last > nl - 1 ? nl - 1 : last;
    for (long y = first; y <= last; y += step) {
        Line row = line_of(g, y);
        double level = mean_of(row, nc, c - 3 < 0 ? 0 : c - 3, c + 3 < nc - 1 ? c + 3 : nc - 1) - bg;
        double centre_level = FIRST_PASS_FRACTION * level;
        double threshold = fmax(centre_level, min_contrast);
        long left, right;
        ends(row, nc, c, bg + threshold, &left, &right);
        double rim = rim_of(row, nc, c, left, right, bg, blob_q, (double)y);
        /* A rim far below the centre (a saturated core, which also stops the search at the
         * core's edge where the rim is OFF): searched again at the rim's own level. */
        if (RIM_FRACTION * rim < centre_level && level > min_contrast) {
            long l2, r2;
            ends(row, nc, c, bg + min_contrast, &l2, &r2);
            rim = rim_of(row, nc, c, l2, r2, bg, blob_q, (double)y);
            threshold = fmax(fmin(centre_level, RIM_FRACTION * rim), min_contrast);
            ends(row, nc, c, bg + threshold, &left, &right);
        }
        if ((left >= 0 || right < nc) && level > min_contrast && rim > min_contrast) {
            rows_out[n] = y;
            gl[n] = left >= 0 ? left + 0.5 : NAN;
            gr[n] = right < nc ? right - 0.5 : NAN;
            rim_out[n] = rim;
            threshold_out[n] = threshold;
            n++;
        }
    }
    return n;
}

/* The chords the outline q (9, across-line coordinates) predicts: its lines within
 * cap_fraction of its half-height, where it is more than 8 px wide.  Out: rows_out and out
 * (3 x nl: guess left, guess right, rim level 3..9 px in minus the background 4..10 px out);
 * returns how many lines, or -1 if q is not an ellipse. */
long predicted_chords(const Region *g, const double *q, double cap_fraction,
                      long *rows_out, double *out)
{
    long nl = g->nl, nc = g->nc;
    double *gl = out, *gr = out + nl, *interior = out + 2 * nl;
    double qa = q[0], qb = 0.5 * (q[1] + q[3]), qc = q[4], qd = 0.5 * (q[2] + q[6]), qe = 0.5 * (q[5] + q[7]);
    double det2 = qa * qc - qb * qb;
    if (!(det2 > 0))
        return -1;
    double u = (qb * qe - qc * qd) / det2, v = (qb * qd - qa * qe) / det2;
    double value = qa * u * u + 2.0 * qb * u * v + qc * v * v + 2.0 * (qd * u + qe * v) + q[8];
    double half_height = sqrt(-value * qa / det2);
    if (!(half_height > 0))
        return -1;
    double half = half_height * cap_fraction;
    long first = (long)ceil(v - half), last = (long)floor(v + half), n = 0;
    first = first < 0 ? 0 : first;
    last = last > nl - 1 ? nl - 1 : last;
    for (long y = first; y <= last; y++) {
        double lo, hi;
        chord(q, (double)y, &lo, &hi);
        if (!(isfinite(lo) && hi - lo > 8))
            continue;
        Line row = line_of(g, y);
        double rim_l = 0.0, rim_r = 0.0, bg_l = 0.0, bg_r = 0.0;
        for (int j = 0; j < 7; j++) {
            rim_l += sample(row, nc, lo + (3 + j));
            rim_r += sample(row, nc, hi - (3 + j));
            bg_l += sample(row, nc, lo - (4 + j));
            bg_r += sample(row, nc, hi + (4 + j));
        }
        rows_out[n] = y;
        gl[n] = lo;
        gr[n] = hi;
        interior[n] = (0.5 * (rim_l + rim_r) - 0.5 * (bg_l + bg_r)) / 7.0;
        n++;
    }
    return n;
}

/* ------------------------------------------------------------------ one pass */

static const double LIT_CAP = 2.0;
static const long LIT_WINDOW = 61;         /* lines over which the brightest set the lit level */
static const double MAX_STRETCH = 3.0;

/* A lamp's body level over its rim's, for a lamp whose light rises toward its rim (an LED ring
 * reaching it): on each of the n lines (rows, chord ends gl, gr) through its middle (chords at
 * least BODY_CHORD_SHARE of the 90th percentile's; at most MAX_BODY_LINES of them, spread
 * evenly), the level 0.35..0.6 of the half chord from the chord's middle over the level 3..9 px
 * inside each end, both over the background 4..10 px outside that end (the stripes scale a
 * line, not its shape).  out[0]: the median over those ends, out[1]: their 90th percentile
 * (under 1 only if the rim is bright all around, not at a few LED spots), out[2]: their 10th
 * percentile (under 1 where spots light some ends); all 0 if fewer than MIN_BODY_ENDS ends have
 * a rim contrast over min_contrast.  Returns 0, -1 if out of memory. */
static const double BODY_CHORD_SHARE = 0.9;
static const long MIN_BODY_ENDS = 5;
#define BODY_SAMPLES 8          /* pixels read on each side of a line's body: its level, not its detail */
static const long MAX_BODY_LINES = 48;

static double body_mean(Line row, long nc, long lo, long hi)   /* row[lo..hi], at most BODY_SAMPLES of it */
{
    if (hi - lo < BODY_SAMPLES)
        return mean_of(row, nc, lo, hi);
    double s = 0.0, step = (double)(hi - lo) / (BODY_SAMPLES - 1);
    for (int j = 0; j < BODY_SAMPLES; j++) {
        long c = lo + lrint(j * step);
        s += at(row, c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c));
    }
    return s / BODY_SAMPLES;
}

/* A line's body level: 0.35..0.6 of its half chord (lo..hi) from its middle, on both sides. */
static double line_body(Line row, long nc, double lo, double hi)
{
    long mid = lrint(0.5 * (lo + hi)), a0 = lrint(0.175 * (hi - lo)), a1 = lrint(0.3 * (hi - lo));
    return 0.5 * (body_mean(row, nc, mid - a1, mid - a0) + body_mean(row, nc, mid + a0, mid + a1));
}

int body_ratio(const Region *g, long n, const long *rows, const double *gl, const double *gr,
               double min_contrast, double *out)
{
    long nc = g->nc, k = 0, q = 0;
    double *chords = malloc(sizeof(double) * (size_t)(n + 1)), *ratio = malloc(sizeof(double) * (size_t)(2 * n + 1));
    out[0] = out[1] = out[2] = 0.0;
    if (!chords || !ratio) {
        free(chords); free(ratio);
        return -1;
    }
    for (long i = 0; i < n; i++)
        if (isfinite(gl[i]) && isfinite(gr[i]))
            chords[k++] = gr[i] - gl[i];
    double longest = k ? select_kth(chords, k, (long)(0.9 * (double)(k - 1))) : 0.0;
    long m = 0;                 /* the lines through the middle: their indices, in chords[] */
    for (long i = 0; i < n; i++) {
        double lo = gl[i], hi = gr[i];
        if (isfinite(lo) && isfinite(hi) && hi - lo >= BODY_CHORD_SHARE * longest && lo - 10.0 >= 0
            && hi + 10.0 <= nc - 1 && rows[i] >= 0 && rows[i] < g->nl)
            chords[m++] = (double)i;
    }
    /* at most MAX_BODY_LINES of them, spread evenly (a median needs no more; a large lamp has hundreds) */
    double stride = m > MAX_BODY_LINES ? (double)(m - 1) / (MAX_BODY_LINES - 1) : 1.0;
    for (long j = 0; j < (m > MAX_BODY_LINES ? MAX_BODY_LINES : m); j++) {
        long i = (long)chords[lrint((double)j * stride)];
        double lo = gl[i], hi = gr[i];
        Line row = line_of(g, rows[i]);
        long l = lrint(lo), h = lrint(hi);
        double body = line_body(row, nc, lo, hi);
        double rim[2] = {mean_of(row, nc, l + 3, l + 9), mean_of(row, nc, h - 9, h - 3)};
        double bg[2] = {mean_of(row, nc, l - 10, l - 4), mean_of(row, nc, h + 4, h + 10)};
        for (int side = 0; side < 2; side++)
            if (rim[side] - bg[side] > min_contrast)
                ratio[q++] = (body - bg[side]) / (rim[side] - bg[side]);
    }
    if (q >= MIN_BODY_ENDS) {
        out[1] = select_kth(ratio, q, (long)(0.9 * (double)(q - 1)));
        out[2] = select_kth(ratio, q, (long)(0.1 * (double)(q - 1)));
        out[0] = median(ratio, q);
    }
    free(chords); free(ratio);
    return 0;
}

/* LED spots that light a lamp's rim at some of its ends only (body_ratio's 10th percentile under
 * SPOT_BODY_RATIO, its 90th not: spots, not an annulus) lift those lines' interior level 2-3x,
 * and the lit test dropped the ON lines between them: a 140 px ring of 8 spots at 0.85 radii
 * had 33 of its 128 lines lit, none near its caps, and came out up to 2.2 % small on one axis.
 * On such a lamp at least SPOT_MIN_WIDTH px wide, a line through its middle (its chord at least
 * SPOT_CHORD_SHARE of the widest) is judged by the lower of its interior and its body level
 * (0.35..0.6 of the half chord from the middle): within 0.83 % on those frames.  Smaller lamps
 * are left alone: there it turned refusals into outlines 2.6-15 % off (a 51 px ring, a 24 px
 * bulb of the luminaire eval). */
static const double SPOT_BODY_RATIO = 0.8;
static const double SPOT_MIN_WIDTH = 100.0;
static const double SPOT_CHORD_SHARE = 0.7;

/* One edge pass over n chords (rows, chords: 3 x n guess left, guess right, interior level):
 * the lit lines (interior >= lit_fraction of the brightest within LIT_WINDOW lines, those
 * capped at LIT_CAP x the upper quartile; in double, so that an exact tie, common with
 * integer DN, is lit whatever the rounding; LED spots: above), at most max_lines of them (> 0) spread evenly,
 * both ends of each; with the outline q (9, or NULL in a first pass) the samples are placed
 * along its normal; near_rim: as edge_crossings; body_cap (> 0): the edge level at most body_cap
 * times the lamp's body level (body_ratio's median beside these chords; over
 * HOTSPOT_BODY_RATIO, the level is taken to the rim along a parabola: edge_crossings' curved).
 * Out (4 x 2n): x, line, plateau, background of the edge points found; counts[0]: lit lines;
 * body (3): body_ratio beside these chords.  Returns the number of points; -1 if out of
 * memory, -2 if a line is outside the region. */
long edge_lines(const Region *g, long n, const long *rows, const double *chords,
                const double *q, double lit_fraction, double min_contrast, long max_lines, long half_window,
                int resample, int near_rim, double body_cap, double *out, long *counts, double *body)
{
    const double *gl = chords, *gr = chords + n, *interior = chords + 2 * n;
    long nc = g->nc;
    counts[0] = 0;
    body[0] = body[1] = body[2] = 0.0;
    if (n == 0)
        return 0;
    double *capped = malloc(sizeof(double) * (size_t)n);
    long *lit = malloc(sizeof(long) * (size_t)n);
    long *r = malloc(sizeof(long) * (size_t)(2 * n));
    /* the edges, as edge_crossings takes them: rows of one (5 x e) buffer, e <= 2 n */
    double *edges = malloc(sizeof(double) * (size_t)(10 * n));
    double *res = malloc(sizeof(double) * (size_t)(8 * n));
    double *level = malloc(sizeof(double) * (size_t)n);     /* what the lit test compares */
    if (!capped || !lit || !r || !edges || !res || !level) {
        free(capped); free(lit); free(r); free(edges); free(res); free(level);
        return -1;
    }
    long status = 0, npts = 0;
    if ((status = body_ratio(g, n, rows, gl, gr, min_contrast, body)) != 0)
        goto done;
    for (long i = 0; i < n; i++)
        level[i] = interior[i];
    double widest = 0.0;
    if (body[2] > 0 && body[2] < SPOT_BODY_RATIO && body[1] >= SPOT_BODY_RATIO)
        for (long i = 0; i < n; i++)
            if (isfinite(gl[i]) && isfinite(gr[i]) && gr[i] - gl[i] > widest)
                widest = gr[i] - gl[i];
    if (widest >= SPOT_MIN_WIDTH) {
        for (long i = 0; i < n; i++) {
            double lo = gl[i], hi = gr[i];
            if (!(isfinite(lo) && isfinite(hi) && hi - lo >= SPOT_CHORD_SHARE * widest))
                continue;
            Line row = line_of(g, rows[i]);
            long l = lrint(lo), h = lrint(hi);
            double b = line_body(row, nc, lo, hi) - 0.5 * (mean_of(row, nc, l - 10, l - 4) + mean_of(row, nc, h + 4, h + 10));
            if (b < level[i])
                level[i] = b;
        }
    }
    for (long i = 0; i < n; i++)
        capped[i] = level[i];
    double cap = LIT_CAP * select_kth(capped, n, (long)(0.75 * (double)(n - 1)));   /* the upper quartile */
    for (long i = 0; i < n; i++)
        capped[i] = fmin(level[i], cap);
    long m = 0;
    for (long i = 0; i < n; i++) {
        /* the window's maximum (the ends repeated: the window clipped), compared inline: a
         * libm fmax per sample was most of the pass */
        long lo = i - LIT_WINDOW / 2 < 0 ? 0 : i - LIT_WINDOW / 2;
        long hi = i + LIT_WINDOW / 2 > n - 1 ? n - 1 : i + LIT_WINDOW / 2;
        double env = capped[lo];
        for (long j = lo + 1; j <= hi; j++)
            env = capped[j] > env ? capped[j] : env;
        if (level[i] >= lit_fraction * env)
            lit[m++] = i;
    }
    counts[0] = m;
    if (max_lines > 0 && m > max_lines) {
        /* spread over the lit lines (numpy's linspace, rounded): a stride can alias with the stripes */
        double step = (double)(m - 1) / (double)(max_lines - 1);
        for (long k = 0; k < max_lines; k++)
            lit[k] = lit[k == max_lines - 1 ? m - 1 : lrint((double)k * step)];
        m = max_lines;
    }
    double qs[9], centre_u = 0.0, centre_v = 0.0;
    if (q) {
        double qa = q[0], qb = q[1], qc = q[4], det2 = qa * qc - qb * qb;
        centre_u = (qb * q[5] - qc * q[2]) / det2;
        centre_v = (qb * q[2] - qa * q[5]) / det2;
        double cv[3] = {centre_u, centre_v, 1.0}, value = 0.0;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                value += cv[i] * q[3 * i + j] * cv[j];
        for (int i = 0; i < 9; i++)
            qs[i] = q[i] / -value;
    }
    long e = 0;
    for (int side = 0; side < 2; side++)
        for (long k = 0; k < m; k++) {
            long i = lit[k];
            double guess = side == 0 ? gl[i] : gr[i], toward = side == 0 ? 1.0 : -1.0;
            double stretch = 1.0, norm = 0.0;
            if (q) {
                double x = isnan(guess) ? 0.0 : guess, y = (double)rows[i];
                double g0 = 2.0 * (x * qs[0] + y * qs[3] + qs[6]), g1 = 2.0 * (x * qs[1] + y * qs[4] + qs[7]);
                norm = fmax(hypot(g0, g1), 1e-300);
                stretch = fmin(norm / fmax(fabs(g0), 1e-300), MAX_STRETCH);
            }
            /* the background samples (4..10 px outside along the normal) must lie inside the region */
            double far_bg = guess - 10.0 * toward * stretch;
            if (!(isfinite(guess) && far_bg >= 0 && far_bg <= nc - 1))
                continue;
            r[e] = rows[i];
            edges[e] = guess;
            edges[2 * n + e] = toward;
            edges[4 * n + e] = stretch;
            edges[6 * n + e] = norm;
            edges[8 * n + e] = 0.5 * (gr[i] - gl[i]);
            e++;
        }
    for (int k = 1; k < 5; k++)          /* close up the rows to e each */
        memmove(edges + k * e, edges + 2 * k * n, sizeof(double) * (size_t)e);
    /* in body levels, measured beside these chords (as the contrasts are) */
    double level_cap = body_cap > 0 ? body_cap * body[0] : 0.0;
    int curved = body[0] >= HOTSPOT_BODY_RATIO;
    if ((status = edge_crossings(g, e, r, edges, min_contrast, half_window, near_rim, level_cap, curved, res)) != 0)
        goto done;
    if (resample) {        /* the levels again beside the crossings found, searched within 3 px */
        for (long i = 0; i < e; i++)
            if (isfinite(res[i]))
                edges[i] = res[i];
        if ((status = edge_crossings(g, e, r, edges, min_contrast, 3, near_rim, level_cap, curved, res)) != 0)
            goto done;
    }
    for (long i = 0; i < e; i++) {
        if (!(res[3 * e + i] > min_contrast && isfinite(res[i])))
            continue;
        out[npts] = res[i];
        out[2 * n + npts] = (double)r[i];
        out[4 * n + npts] = res[e + i];
        out[6 * n + npts] = res[2 * e + i];
        npts++;
    }
done:
    free(capped); free(lit); free(r); free(edges); free(res); free(level);
    return status < 0 ? status : npts;
}

/* ------------------------------------------------------------------ roughness */

/* How far n edge points (pts: n x 2 as (across, line)) lie off the outline q (9), both in
 * region coordinates, in DN: out[0] the rms over the points of their distance off the outline
 * (dist: n px, or NULL: their Sampson distances to q) times the edge's slope there (DN per px
 * of normal distance, from the pixels either side along the line, placed as the passes place
 * their samples); out[1] the pixel noise beside them: the rms of the second differences along
 * each line 3..9 px inside, over sqrt(6).  Returns 0; -1 if q is not an ellipse, -2 if a
 * point's line is outside the region. */
int edge_roughness(const Region *g, long n, const double *pts, const double *q, const double *dist,
                   double *out)
{
    long nc = g->nc, m = 0;
    double qa = q[0], qb = 0.5 * (q[1] + q[3]), qd = 0.5 * (q[2] + q[6]);
    if (!(qa * q[4] - qb * qb > 0))
        return -1;
    double residual = 0.0, noise = 0.0;
    for (long i = 0; i < n; i++) {
        double x = pts[2 * i], y = pts[2 * i + 1], d;
        long line = lrint(y);
        if (line < 0 || line >= g->nl)
            return -2;
        Line row = line_of(g, line);
        if (dist)
            d = dist[i];
        else
            sampson_distances(q, pts + 2 * i, 1, &d);
        double g0 = 2.0 * (x * q[0] + y * q[3] + q[6]), g1 = 2.0 * (x * q[1] + y * q[4] + q[7]);
        double stretch = fmin(hypot(g0, g1) / fmax(fabs(g0), 1e-300), MAX_STRETCH);
        double inw = x < -(qb * y + qd) / qa ? 1.0 : -1.0;     /* toward the chord's middle */
        double slope = 0.5 * (sample(row, nc, x + inw * stretch) - sample(row, nc, x - inw * stretch));
        residual += d * slope * d * slope;
        double v[7];
        for (int j = 0; j < 7; j++)
            v[j] = sample(row, nc, x + inw * (3 + j));
        for (int j = 1; j < 6; j++) {
            double dd = v[j - 1] - 2.0 * v[j] + v[j + 1];
            noise += dd * dd;
            m++;
        }
    }
    out[0] = n ? sqrt(residual / (double)n) : NAN;
    out[1] = m ? sqrt(noise / (6.0 * (double)m)) : NAN;
    return 0;
}
