/* The sub-pixel edge crossings of a lamp's lines: see crossings.py, which builds this file
 * (receiver/image/native.py) and documents the arguments and the edge model.
 *
 * a: the lamp's region, nl lines x nc across, row-major float.  Per edge i < n: line r[i],
 * and in edges (5 x n): guess g, direction inw (+1 / -1) toward the lamp, stretch st,
 * |grad rho^2| gr, half chord room (NaN: one side cut off).  Out (4 x n): x (NaN where there is
 * no edge), plateau, background, contrast.  Returns 0; -1 if out of memory, -2 if a line is
 * outside the region.
 */
#include <math.h>
#include <stdlib.h>

/* Samples beside an edge at normal distances 3..15 px inside and 4..16 px outside: the plateau
 * and the background are the means of the first 7, their slopes from all 13. */
#define N_SIDE 13
#define N_MEAN 7
/* The level a candidate edge position must reach half of: 3, 4, 5 px further inside. */
#define N_EDGE 3

/* A small lamp's plateau and edge level are sampled no deeper than this share of its half
 * chord: 3..9 px inside a 10-30 px disc is its centre, and a hotspot there put the half-level
 * high and the outline 10-30 % small. */
static const double SMALL_PLATEAU_SHARE = 0.3;
/* A lamp's rim slope k (per unit rho^2, relative to the contrast) and its glare slope kb (per
 * px, relative to the contrast) are clipped to these, and measured from this many lines at least. */
static const double MAX_RIM_SLOPE = 1.0;
static const double MAX_GLARE_SLOPE = 0.05;
static const long MIN_SLOPE_LINES = 10;

static float sample(const float *row, long nc, double x)
{
    long c = lrint(x);                      /* half to even (the default rounding), as numpy rint */
    return row[c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c)];
}

static int by_value(const void *pa, const void *pb)
{
    double a = *(const double *)pa, b = *(const double *)pb;
    return (a > b) - (a < b);
}

static double median(double *v, long m)    /* sorts v */
{
    qsort(v, (size_t)m, sizeof *v, by_value);
    return m % 2 ? v[m / 2] : 0.5 * (v[m / 2 - 1] + v[m / 2]);
}

static double clip(double v, double lo, double hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

int edge_crossings(const float *a, long nl, long nc, long n, const long *r, const double *edges,
                   double min_contrast, long half_window, double *out)
{
    const double *g = edges, *inw = edges + n, *st = edges + 2 * n, *gr = edges + 3 * n, *room = edges + 4 * n;
    double *x = out, *plateau = out + n, *background = out + 2 * n, *contrast = out + 3 * n;
    for (long i = 0; i < n; i++)
        if (r[i] < 0 || r[i] >= nl)
            return -2;
    double *inner = malloc(sizeof(double) * (size_t)(n * N_SIDE + 1));
    double *outer = malloc(sizeof(double) * (size_t)(n * N_SIDE + 1));
    double *ks = malloc(sizeof(double) * (size_t)(n + 1));
    double *kbs = malloc(sizeof(double) * (size_t)(n + 1));
    char *slope_line = malloc((size_t)n + 1);
    if (!inner || !outer || !ks || !kbs || !slope_line) {
        free(inner); free(outer); free(ks); free(kbs); free(slope_line);
        return -1;
    }
    long m = 0;
    for (long i = 0; i < n; i++) {
        const float *row = a + r[i] * nc;
        double step = inw[i] * st[i], p = 0.0, b = 0.0;
        for (int j = 0; j < N_SIDE; j++) {
            inner[i * N_SIDE + j] = sample(row, nc, g[i] + step * (3 + j));
            outer[i * N_SIDE + j] = sample(row, nc, g[i] - step * (4 + j));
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
        double far_out = g[i] - 16.0 * step;
        slope_line[i] = 15.0 * st[i] < room[i] && far_out >= 0 && far_out <= nc - 1
                        && contrast[i] > min_contrast && gr[i] > 0;
        m += slope_line[i];
    }
    double k = 0.0, kb = 0.0;
    if (m >= MIN_SLOPE_LINES) {
        long q = 0;
        for (long i = 0; i < n; i++) {
            if (!slope_line[i])
                continue;
            double si = 0.0, so = 0.0;
            for (int j = 0; j < N_SIDE; j++) {
                double t = (j - 6.0) / 182.0;          /* least-squares slope weights */
                si += inner[i * N_SIDE + j] * t;
                so += outer[i * N_SIDE + j] * t;
            }
            ks[q] = si / (contrast[i] * gr[i]);
            kbs[q] = so / contrast[i];
            q++;
        }
        k = clip(median(ks, m), -MAX_RIM_SLOPE, MAX_RIM_SLOPE);
        kb = clip(median(kbs, m), -MAX_GLARE_SLOPE, MAX_GLARE_SLOPE);
    }
    for (long i = 0; i < n; i++) {
        const float *row = a + r[i] * nc;
        double deepest = isnan(room[i]) ? INFINITY : fmax(SMALL_PLATEAU_SHARE * room[i], 3.0);
        double weight[N_EDGE], count = 0.0, lever = 0.0;
        long depth[N_EDGE];
        for (int j = 0; j < N_EDGE; j++) {
            weight[j] = 3 + j <= deepest ? 1.0 : 0.0;
            count += weight[j];
            lever += (3 + j) * weight[j];
            depth[j] = lrint(inw[i] * st[i] * (3 + j));
        }
        lever /= count;
        double bg0 = background[i] - 7.0 * kb * contrast[i];
        double below = lever * k * gr[i] * contrast[i] + bg0;
        long toward = (long)inw[i];
        long first = lrint(g[i]) - toward * (half_window + 1);
        double h_out = 0.0;
        int ok_out = 0;
        x[i] = NAN;
        for (long s = 0; s < 2 * half_window + 3; s++) {      /* outside -> inside */
            long pos = first + toward * s;
            double level = 0.0;
            for (int j = 0; j < N_EDGE; j++) {
                long c = pos + depth[j];
                level += row[c < 0 ? 0 : (c > nc - 1 ? nc - 1 : c)] * (weight[j] / count);
            }
            level -= below;
            double h = row[pos < 0 ? 0 : (pos > nc - 1 ? nc - 1 : pos)] - bg0 - 0.5 * level;
            int ok = level > min_contrast && pos >= 0 && pos <= nc - 1;
            if (s > 0 && h_out < 0 && h >= 0 && ok_out && ok) {
                x[i] = (double)(pos - toward) + inw[i] * h_out / (h_out - h);
                break;
            }
            h_out = h;
            ok_out = ok;
        }
    }
    free(inner); free(outer); free(ks); free(kbs); free(slope_line);
    return 0;
}
