/* The direct least-squares ellipse through edge points: see ellipse.fit_ellipse_direct, which
 * builds this file (receiver/native.py) and documents the method.
 *
 * fit_conic(pts (n x 2), n, q (9), aux (21)): 0 and the conic in q; -1 if the points are
 * degenerate; -2 if no ellipse fits them; 1 if the reduced 3x3 problem (aux[0..9), row-major)
 * has no three distinct real eigenvalues: the caller solves it with a general eigensolver and
 * hands the eigenvector to conic_from_reduced(a1 (3), aux, q), aux[9..21) being what that
 * needs (t, mean, scale).  inliers(...): which points a robust refit keeps.
 */
#include <math.h>
#include <stdlib.h>

#include "../geometry/sampson.h"
#include "select.h"

static int inverse3(const double m[9], double out[9])
{
    double a = m[0], b = m[1], c = m[2], d = m[3], e = m[4], f = m[5], g = m[6], h = m[7], i = m[8];
    double co0 = e * i - f * h, co1 = f * g - d * i, co2 = d * h - e * g;
    double det = a * co0 + b * co1 + c * co2;
    if (det == 0 || !isfinite(det))
        return 0;
    double v[9] = {co0, c * h - b * i, b * f - c * e, co1, a * i - c * g, c * d - a * f, co2, b * g - a * h, a * e - b * d};
    for (int k = 0; k < 9; k++)
        out[k] = v[k] / det;
    return 1;
}

/* Halir-Flusser's eigenvector of the reduced m with 4ac - b^2 > 0, the smallest |eigenvalue|
 * among such: 1 and out; 0 if none is an ellipse; -1 if the characteristic cubic has no
 * three distinct real roots (the caller's general eigensolver decides). */
static int ellipse_eigenvector(const double m[9], double out[3])
{
    double a = m[0], b = m[1], c = m[2], d = m[3], e = m[4], f = m[5], g = m[6], h = m[7], i = m[8];
    double tr = a + e + i;
    double minors = a * e - b * d + a * i - c * g + e * i - f * h;
    double det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g);
    double p = minors - tr * tr / 3.0;
    double q = -2.0 * tr * tr * tr / 27.0 + tr * minors / 3.0 - det;
    if (!(p < 0))
        return -1;
    double r = 2.0 * sqrt(-p / 3.0), arg = 3.0 * q / (p * r);
    if (!(arg >= -1.0 && arg <= 1.0))
        return -1;
    double phi = acos(arg) / 3.0, best_lam = INFINITY;
    int found = 0;
    for (int k = 0; k < 3; k++) {
        double lam = r * cos(phi - 2.0 * M_PI * k / 3.0) + tr / 3.0;
        double rows[3][3] = {{a - lam, b, c}, {d, e - lam, f}, {g, h, i - lam}};
        static const int pairs[3][2] = {{0, 1}, {0, 2}, {1, 2}};
        double v[3] = {0, 0, 0}, norm2 = 0.0, scale2 = 0.0;
        for (int s = 0; s < 3; s++) {
            const double *u = rows[pairs[s][0]], *w = rows[pairs[s][1]];
            double x[3] = {u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]};
            double nx = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
            if (nx > norm2) {
                v[0] = x[0], v[1] = x[1], v[2] = x[2];
                norm2 = nx;
            }
        }
        for (int s = 0; s < 9; s++)
            scale2 += rows[s / 3][s % 3] * rows[s / 3][s % 3];
        if (norm2 == 0.0 || norm2 <= 1e-20 * scale2 * scale2)
            return -1;                      /* a repeated root: no unique eigenvector */
        if (4 * v[0] * v[2] - v[1] * v[1] > 0 && fabs(lam) < best_lam) {
            best_lam = fabs(lam);
            out[0] = v[0], out[1] = v[1], out[2] = v[2];
            found = 1;
        }
    }
    return found;
}

/* The conic of the points from the reduced problem's eigenvector a1: the linear part t a1,
 * taken back through p_norm = scale (p - mean), then symmetric, unit Frobenius norm, negative
 * inside. */
void conic_from_reduced(const double *a1, const double *aux, double *q)
{
    const double *t = aux + 9;
    double mu = aux[18], mv = aux[19], scale = aux[20];
    double a[6] = {a1[0], a1[1], a1[2], 0, 0, 0};
    for (int k = 0; k < 3; k++)
        a[3 + k] = t[3 * k] * a1[0] + t[3 * k + 1] * a1[1] + t[3 * k + 2] * a1[2];
    double A = a[0], B = a[1] / 2, C = a[2], D = a[3] / 2, E = a[4] / 2, F = a[5], s2 = scale * scale;
    double qa = A * s2, qb = B * s2, qc = C * s2;
    double qd = scale * D - (qa * mu + qb * mv), qe = scale * E - (qb * mu + qc * mv);
    double qf = (A * mu * mu + 2 * B * mu * mv + C * mv * mv) * s2 - 2 * scale * (D * mu + E * mv) + F;
    double v[9] = {qa, qb, qd, qb, qc, qe, qd, qe, qf}, norm = 0.0;
    for (int k = 0; k < 9; k++)
        norm += v[k] * v[k];
    norm = sqrt(norm);
    for (int k = 0; k < 9; k++)
        v[k] /= norm;
    /* the sign: negative at the centre (no centre: as it is) */
    double det2 = v[0] * v[4] - v[1] * v[1], sign = 1.0;
    if (det2 != 0) {
        double u = (v[1] * v[5] - v[4] * v[2]) / det2, w = (v[1] * v[2] - v[0] * v[5]) / det2;
        double value = v[0] * u * u + 2.0 * v[1] * u * w + v[4] * w * w + 2.0 * (v[2] * u + v[5] * w) + v[8];
        if (value > 0)
            sign = -1.0;
    }
    for (int k = 0; k < 9; k++)
        q[k] = sign * v[k];
}

int fit_conic(const double *pts, long n, double *q, double *aux)
{
    double mu = 0.0, mv = 0.0, ss = 0.0;
    for (long k = 0; k < n; k++) {
        mu += pts[2 * k];
        mv += pts[2 * k + 1];
    }
    mu /= (double)n;
    mv /= (double)n;
    for (long k = 0; k < n; k++) {
        double du = pts[2 * k] - mu, dv = pts[2 * k + 1] - mv;
        ss += du * du + dv * dv;
    }
    double scale = sqrt(2.0 * (double)n / ss);     /* Hartley: RMS distance sqrt(2) */
    double S[6][6] = {{0}};
    for (long k = 0; k < n; k++) {
        double x = (pts[2 * k] - mu) * scale, y = (pts[2 * k + 1] - mv) * scale;
        double row[6] = {x * x, x * y, y * y, x, y, 1.0};
        for (int i = 0; i < 6; i++)
            for (int j = i; j < 6; j++)
                S[i][j] += row[i] * row[j];
    }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < i; j++)
            S[i][j] = S[j][i];
    double s3[9], s3inv[9], t[9], m[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            s3[3 * i + j] = S[3 + i][3 + j];
    if (!inverse3(s3, s3inv))
        return -1;
    for (int i = 0; i < 3; i++)            /* t = -S3^-1 S2^T */
        for (int j = 0; j < 3; j++) {
            double v = 0.0;
            for (int k = 0; k < 3; k++)
                v -= s3inv[3 * i + k] * S[j][3 + k];
            t[3 * i + j] = v;
        }
    double full[9];
    for (int i = 0; i < 3; i++)            /* S1 + S2 t */
        for (int j = 0; j < 3; j++) {
            double v = S[i][j];
            for (int k = 0; k < 3; k++)
                v += S[i][3 + k] * t[3 * k + j];
            full[3 * i + j] = v;
        }
    for (int j = 0; j < 3; j++) {          /* C1^-1 M, for 4ac - b^2 = 1 */
        m[j] = full[6 + j] / 2;
        m[3 + j] = -full[3 + j];
        m[6 + j] = full[j] / 2;
    }
    for (int k = 0; k < 9; k++) {
        aux[k] = m[k];
        aux[9 + k] = t[k];
    }
    aux[18] = mu, aux[19] = mv, aux[20] = scale;
    double a1[3];
    int found = ellipse_eigenvector(m, a1);
    if (found < 0)
        return 1;
    if (!found)
        return -2;
    conic_from_reduced(a1, aux, q);
    return 0;
}

/* The points (n x 2) to keep after a fit q: keep[i] = 1 where |Sampson distance| <=
 * max(outlier_px, 4 x 1.4826 x the median absolute deviation of the distances).  Returns how
 * many are kept, -1 if out of memory. */
long inliers(const double *q, const double *pts, long n, double outlier_px, unsigned char *keep)
{
    double *r = malloc((2 * (size_t)n + 1) * sizeof *r), *work = r + n;     /* (+1: never malloc(0)) */
    if (!r)
        return -1;
    sampson_distances(q, pts, n, r);
    for (long i = 0; i < n; i++)
        work[i] = r[i];
    double centre = median(work, n);
    for (long i = 0; i < n; i++)
        work[i] = fabs(r[i] - centre);
    double sigma = 1.4826 * median(work, n), limit = 4.0 * sigma > outlier_px ? 4.0 * sigma : outlier_px;
    long kept = 0;
    for (long i = 0; i < n; i++) {
        keep[i] = fabs(r[i]) <= limit;
        kept += keep[i];
    }
    free(r);
    return kept;
}
