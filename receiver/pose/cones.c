/* Circle pose from image conics: see candidates.circle_candidates, which builds this file
 * (receiver/native.py) and documents the formulas and frames.
 *
 * cone_stack(conics (m x 9), m, f (n), n, cx, cy, a, out (m x n x 9)): each conic
 * symmetrised, scaled to unit norm and signed (+, +, -), then K^T C K / f^2.
 * circle_candidates(conics, m, f, n, cx, cy, a, radii (m), nrm, ctr (m n x 2 x 3 each; ctr
 * NULL: normals only)): each cone's eigen-decomposition (cyclic Jacobi), then both circles.
 */
#include <math.h>
#include <stddef.h>

#include "jacobi.h"

/* The conic q symmetrised, scaled to unit norm and signed so that its 2x2 block is positive. */
static void signed_unit(const double *q, double *c)
{
    double norm = 0.0;
    for (int r = 0; r < 3; r++)
        for (int s = 0; s < 3; s++)
            c[3 * r + s] = 0.5 * (q[3 * r + s] + q[3 * s + r]);
    for (int k = 0; k < 9; k++)
        norm += c[k] * c[k];
    double scale = copysign(1.0, c[0] + c[4]) / sqrt(norm);
    for (int k = 0; k < 9; k++)
        c[k] *= scale;
}

/* K^T c K / f^2 of one signed unit conic c at one focal length. */
static void cone(const double *c, double f, double cx, double cy, double a, double *o)
{
    /* K / f = [[1, 0, cx / f], [0, a, cy / f], [0, 0, 1 / f]] */
    double k[9] = {1.0, 0.0, cx * (1.0 / f), 0.0, a, cy * (1.0 / f), 0.0, 0.0, 1.0 / f};
    double kc[9];
    for (int r = 0; r < 3; r++)          /* (K^T C) K, in numpy's order */
        for (int s = 0; s < 3; s++)
            kc[3 * r + s] = k[r] * c[s] + k[3 + r] * c[3 + s] + k[6 + r] * c[6 + s];
    for (int r = 0; r < 3; r++)
        for (int s = 0; s < 3; s++)
            o[3 * r + s] = kc[3 * r] * k[s] + kc[3 * r + 1] * k[3 + s] + kc[3 * r + 2] * k[6 + s];
}

void cone_stack(const double *conics, long m, const double *f, long n, double cx, double cy, double a,
                double *out)
{
    for (long i = 0; i < m; i++) {
        double c[9];
        signed_unit(conics + 9 * i, c);
        for (long j = 0; j < n; j++)
            cone(c, f[j], cx, cy, a, out + 9 * (i * n + j));
    }
}

/* Eigenvalues w (ascending) and eigenvectors (the columns of v, row-major) of a symmetric 3x3
 * matrix (jacobi.h). */
static void eigh3(const double *m, double *w, double *v)
{
    double a[3][3], e[3][3];
    for (int r = 0; r < 3; r++)
        for (int s = 0; s < 3; s++)
            a[r][s] = m[3 * r + s];
    jacobi_eigh(3, &a[0][0], &e[0][0]);
    int order[3] = {0, 1, 2};
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 2 - i; j++)
            if (a[order[j + 1]][order[j + 1]] < a[order[j]][order[j]]) {
                int t = order[j];
                order[j] = order[j + 1];
                order[j + 1] = t;
            }
    for (int k = 0; k < 3; k++) {
        w[k] = a[order[k]][order[k]];
        for (int r = 0; r < 3; r++)
            v[3 * r + k] = e[r][order[k]];
    }
}

/* Both circles of radius r on the cone with eigenvalues w (ascending) and eigenvectors v. */
static void circles(const double *w, const double *ve, double r, double *nrm, double *ctr)
{
    double l3 = w[0], l2 = w[1], l1 = w[2], den = l1 - l3;
    /* lambda1 - lambda2 goes slightly negative from rounding for a circle seen head-on */
    double sa = sqrt(fmax((l1 - l2) / den, 0.0)), sb = sqrt(fmax((l2 - l3) / den, 0.0));
    double b[3] = {sb * ve[0], sb * ve[3], sb * ve[6]};
    double p = l3 / l2, q = l1 / l2;
    double z0 = r * l2 / sqrt(fmax(-l1 * l3, 1e-300));
    for (int s = 0; s < 2; s++) {
        double sign = s == 0 ? 1.0 : -1.0;
        double ac[3] = {sa * ve[2] * sign, sa * ve[5] * sign, sa * ve[8] * sign};
        double side = copysign(1.0, p * ac[2] - q * b[2]);
        double *no = nrm + 3 * s;
        for (int k = 0; k < 3; k++)
            no[k] = side * (b[k] - ac[k]);
        if (ctr) {
            double *co = ctr + 3 * s;
            for (int k = 0; k < 3; k++)
                co[k] = (side * (p * ac[k] - q * b[k])) * z0;
        }
    }
}

void circle_candidates(const double *conics, long m, const double *f, long n, double cx, double cy, double a,
                       const double *radii, double *nrm, double *ctr)
{
    for (long i = 0; i < m; i++) {
        double c[9];
        signed_unit(conics + 9 * i, c);
        for (long j = 0; j < n; j++) {
            long e = i * n + j;
            double q[9], w[3], v[9];
            cone(c, f[j], cx, cy, a, q);
            eigh3(q, w, v);
            circles(w, v, radii[i], nrm + 6 * e, ctr ? ctr + 6 * e : NULL);
        }
    }
}
