/* The marginalised lamp alignment's residuals and noise: see marginal.LampAlignment, which
 * builds this file (receiver/native.py) and documents the model and frames.
 *
 * Candidates are laid out as marginal._candidates: per lamp and focal length (or perturbed
 * ellipse) two candidates of 6 (centre, normal; camera frame).
 *
 * state(m, cn (m x 3 x 2 x 6: at log f - h, log f, log f + h), h, R (9), t (3), centres_w (m x 3),
 * whiten (m x 25), raw (m x 5 x 8), we (m x 5 x 8), s_inv_e (m x 5)): the residuals and Jacobian
 * before (raw) and after (we) whitening, and S^-1 e.
 * noise(m, cn (m x 6 x 2 x 6), R, h (m x 5), covs (m x 25), prior (m x 25), E (m x 25),
 * whiten (2 x m x 25)): E and the whitening of S with and without the installation; 0, or -1
 * if an S is not positive definite.
 * choose(n, pairs (n x 2 x 6), R (9) or NULL, ref (n x 3), out (n x 6)): of each pair the
 * candidate facing down under R, or (R NULL) the one closer to its reference normal.
 * weighted_alignment(m, centres_c (m x 3), normals_c (m x 3), centres_w (m x 3), w_centre (m),
 * w_normal (m), R (9), t (3)): marginal.weighted_alignment.
 */
#include <math.h>

#include "jacobi.h"

/* Of two candidates (2 x 6) the one whose normal R turns more toward world -z. */
static const double *facing_down(const double *pair, const double *R)
{
    double z0 = R[6] * pair[3] + R[7] * pair[4] + R[8] * pair[5];
    double z1 = R[6] * pair[9] + R[7] * pair[10] + R[8] * pair[11];
    return z1 < z0 ? pair + 6 : pair;
}

/* Of two candidates the one whose normal is closer to the reference normal ref. */
static const double *closest(const double *pair, const double *ref)
{
    double s = 0.0;
    for (int k = 0; k < 3; k++)
        s += (pair[9 + k] - pair[3 + k]) * ref[k];
    return s > 0 ? pair + 6 : pair;
}

static void rotate(const double *R, const double *x, double *out)
{
    for (int r = 0; r < 3; r++)
        out[r] = R[3 * r] * x[0] + R[3 * r + 1] * x[1] + R[3 * r + 2] * x[2];
}

/* out (5 x cols) = W (5 x 5) x in (5 x cols); transposed: W^T. */
static void times(const double *W, const double *in, int cols, int transposed, double *out)
{
    for (int r = 0; r < 5; r++)
        for (int c = 0; c < cols; c++) {
            double s = 0.0;
            for (int k = 0; k < 5; k++)
                s += (transposed ? W[5 * k + r] : W[5 * r + k]) * in[cols * k + c];
            out[cols * r + c] = s;
        }
}

void state(long m, const double *cn, double logf_step, const double *R, const double *t, const double *centres_w,
           const double *whiten, double *raw, double *we, double *s_inv_e)
{
    for (long i = 0; i < m; i++) {
        const double *lamp = cn + 36 * i;                   /* (3 f, 2, 6) */
        const double *ref = facing_down(lamp + 12, R) + 3;
        double rc[3][3], tilt[3][2];
        for (int j = 0; j < 3; j++) {
            const double *c = closest(lamp + 12 * j, ref);
            double mw[3];
            rotate(R, c, rc[j]);
            rotate(R, c + 3, mw);
            tilt[j][0] = mw[0] / -mw[2];
            tilt[j][1] = mw[1] / -mw[2];
        }
        double *o = raw + 40 * i;                           /* (5, 8): e, then d e / d (t, w, log f) */
        for (int k = 0; k < 40; k++)
            o[k] = 0.0;
        for (int k = 0; k < 3; k++) {
            o[8 * k] = rc[1][k] + t[k] - centres_w[3 * i + k];
            o[8 * k + 1 + k] = 1.0;
            o[8 * k + 7] = (rc[2][k] - rc[0][k]) / (2.0 * logf_step);
        }
        /* d (R c) / d w = -[R c]x for a turn w on the world side */
        double x = rc[1][0], y = rc[1][1], z = rc[1][2];
        o[4] = 0.0, o[5] = z, o[6] = -y;
        o[12] = -z, o[13] = 0.0, o[14] = x;
        o[20] = y, o[21] = -x, o[22] = 0.0;
        /* d tilt / d w (d m = w x m), with (u, v) = -tilt */
        double u = -tilt[1][0], v = -tilt[1][1];
        o[24] = tilt[1][0], o[28] = u * v, o[29] = -1.0 - u * u, o[30] = v;
        o[32] = tilt[1][1], o[36] = 1.0 + v * v, o[37] = -u * v, o[38] = -u;
        o[31] = (tilt[2][0] - tilt[0][0]) / (2.0 * logf_step);
        o[39] = (tilt[2][1] - tilt[0][1]) / (2.0 * logf_step);
        const double *w = whiten + 25 * i;
        double *wo = we + 40 * i, e[5];
        times(w, o, 8, 0, wo);
        for (int k = 0; k < 5; k++)
            e[k] = wo[8 * k];
        times(w, e, 1, 1, s_inv_e + 5 * i);
    }
}

/* The inverse of the lower Cholesky factor of a symmetric positive definite 5 x 5 matrix a;
 * -1 if it is not positive definite. */
static int inverse_cholesky(const double *a, double *out)
{
    double l[25] = {0};
    for (int j = 0; j < 5; j++) {
        double d = a[6 * j];
        for (int k = 0; k < j; k++)
            d -= l[5 * j + k] * l[5 * j + k];
        if (!(d > 0.0))
            return -1;
        l[6 * j] = sqrt(d);
        for (int r = j + 1; r < 5; r++) {
            double s = a[5 * r + j];
            for (int k = 0; k < j; k++)
                s -= l[5 * r + k] * l[5 * j + k];
            l[5 * r + j] = s / l[6 * j];
        }
    }
    for (int k = 0; k < 25; k++)
        out[k] = 0.0;
    for (int c = 0; c < 5; c++) {                /* forward substitution, column by column */
        out[6 * c] = 1.0 / l[6 * c];
        for (int r = c + 1; r < 5; r++) {
            double s = 0.0;
            for (int k = c; k < r; k++)
                s += l[5 * r + k] * out[5 * k + c];
            out[5 * r + c] = -s / l[6 * r];
        }
    }
    return 0;
}

int noise(long m, const double *cn, const double *R, const double *h, const double *covs, const double *prior,
          double *E, double *whiten)
{
    for (long i = 0; i < m; i++) {
        const double *lamp = cn + 72 * i;                   /* (6 ellipses, 2, 6) */
        const double *base = facing_down(lamp, R);
        double mw[3];
        rotate(R, base + 3, mw);
        /* d tilt / d m of tilt(m) = (m_x, m_y) / -m_z, at the base ellipse's normal (world) */
        double dt[2][3] = {{-1.0 / mw[2], 0.0, mw[0] / (mw[2] * mw[2])},
                           {0.0, -1.0 / mw[2], mw[1] / (mw[2] * mw[2])}};
        double *Ei = E + 25 * i;
        for (int g = 0; g < 5; g++) {
            const double *c = closest(lamp + 12 * (g + 1), base + 3);
            double d[6], dc[3], dn[3];
            for (int k = 0; k < 6; k++)
                d[k] = c[k] - base[k];
            rotate(R, d, dc);
            rotate(R, d + 3, dn);
            double step = h[5 * i + g];
            for (int k = 0; k < 3; k++) {
                dc[k] /= step;
                dn[k] /= step;
            }
            for (int k = 0; k < 3; k++)
                Ei[5 * k + g] = dc[k];
            for (int k = 0; k < 2; k++)
                Ei[5 * (3 + k) + g] = dt[k][0] * dn[0] + dt[k][1] * dn[1] + dt[k][2] * dn[2];
        }
        double et[25], ec[25], s[25], sp[25];       /* E^T, E Sigma, E Sigma E^T (+ the installation) */
        for (int r = 0; r < 5; r++)
            for (int c = 0; c < 5; c++)
                et[5 * r + c] = Ei[5 * c + r];
        times(Ei, covs + 25 * i, 5, 0, ec);
        times(ec, et, 5, 0, s);
        for (int k = 0; k < 25; k++)
            sp[k] = s[k] + prior[25 * i + k];
        if (inverse_cholesky(sp, whiten + 25 * i) != 0 || inverse_cholesky(s, whiten + 25 * (m + i)) != 0)
            return -1;
    }
    return 0;
}

void choose(long n, const double *pairs, const double *R, const double *ref, double *out)
{
    for (long i = 0; i < n; i++) {
        const double *pair = pairs + 12 * i;
        const double *c = R ? facing_down(pair, R) : closest(pair, ref + 3 * i);
        for (int k = 0; k < 6; k++)
            out[6 * i + k] = c[k];
    }
}

/* The rotation R (camera to world) maximising trace(R h), h = sum_k b_k a_k^T over pairs of
 * camera-frame b and world-frame a, is that of the unit quaternion along the eigenvector of the
 * largest eigenvalue of Horn's symmetric 4x4 matrix of h (Horn 1987): always a rotation, where
 * h's SVD can give a reflection to be turned back. */
static void horn_rotation(const double h[3][3], double *R)
{
    double n[16] = {
        h[0][0] + h[1][1] + h[2][2], h[1][2] - h[2][1], h[2][0] - h[0][2], h[0][1] - h[1][0],
        h[1][2] - h[2][1], h[0][0] - h[1][1] - h[2][2], h[0][1] + h[1][0], h[2][0] + h[0][2],
        h[2][0] - h[0][2], h[0][1] + h[1][0], -h[0][0] + h[1][1] - h[2][2], h[1][2] + h[2][1],
        h[0][1] - h[1][0], h[2][0] + h[0][2], h[1][2] + h[2][1], -h[0][0] - h[1][1] + h[2][2]};
    double e[16];
    jacobi_eigh(4, n, e);
    int top = 0;
    for (int k = 1; k < 4; k++)
        top = n[5 * k] > n[5 * top] ? k : top;
    double w = e[top], x = e[4 + top], y = e[8 + top], z = e[12 + top];
    double norm = sqrt(w * w + x * x + y * y + z * z);
    w /= norm, x /= norm, y /= norm, z /= norm;
    R[0] = w * w + x * x - y * y - z * z, R[1] = 2.0 * (x * y - w * z), R[2] = 2.0 * (x * z + w * y);
    R[3] = 2.0 * (x * y + w * z), R[4] = w * w - x * x + y * y - z * z, R[5] = 2.0 * (y * z - w * x);
    R[6] = 2.0 * (x * z - w * y), R[7] = 2.0 * (y * z + w * x), R[8] = w * w - x * x - y * y + z * z;
}

void weighted_alignment(long m, const double *centres_c, const double *normals_c, const double *centres_w,
                        const double *w_centre, const double *w_normal, double *R, double *t)
{
    double total = 0.0, c_bar[3] = {0, 0, 0}, w_bar[3] = {0, 0, 0}, h[3][3] = {{0}};
    for (long k = 0; k < m; k++)
        total += w_centre[k];
    for (long k = 0; k < m; k++)
        for (int i = 0; i < 3; i++) {
            c_bar[i] += w_centre[k] / total * centres_c[3 * k + i];
            w_bar[i] += w_centre[k] / total * centres_w[3 * k + i];
        }
    for (long k = 0; k < m; k++)
        for (int i = 0; i < 3; i++) {
            double b = w_centre[k] * (centres_c[3 * k + i] - c_bar[i]);
            for (int j = 0; j < 3; j++)
                h[i][j] += b * (centres_w[3 * k + j] - w_bar[j]);
            h[i][2] -= w_normal[k] * normals_c[3 * k + i];      /* the normals' term, against (0, 0, -1) */
        }
    horn_rotation(h, R);
    double rc[3];
    rotate(R, c_bar, rc);
    for (int i = 0; i < 3; i++)
        t[i] = w_bar[i] - rc[i];
}
