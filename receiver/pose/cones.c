/* Circle pose from image conics, around numpy's eigh: see candidates.circle_candidates, which
 * builds this file (receiver/native.py) and documents the formulas and frames.
 *
 * cone_stack(conics (m x 9), m, f (n), n, cx, cy, a, out (m x n x 9)): each conic
 * symmetrised, scaled to unit norm and signed (+, +, -), then K^T C K / f^2.
 * candidates(w (m n x 3), v (m n x 9, eigenvectors as columns), radii (m), m, n, nrm, ctr
 * (m n x 2 x 3 each; ctr NULL: normals only)).
 */
#include <math.h>

void cone_stack(const double *conics, long m, const double *f, long n, double cx, double cy, double a,
                double *out)
{
    for (long i = 0; i < m; i++) {
        const double *q = conics + 9 * i;
        double c[9], norm = 0.0;
        for (int r = 0; r < 3; r++)
            for (int s = 0; s < 3; s++)
                c[3 * r + s] = 0.5 * (q[3 * r + s] + q[3 * s + r]);
        for (int k = 0; k < 9; k++)
            norm += c[k] * c[k];
        double scale = copysign(1.0, c[0] + c[4]) / sqrt(norm);
        for (int k = 0; k < 9; k++)
            c[k] *= scale;
        for (long j = 0; j < n; j++) {
            /* K / f = [[1, 0, cx / f], [0, a, cy / f], [0, 0, 1 / f]] */
            double k[9] = {1.0, 0.0, cx * (1.0 / f[j]), 0.0, a, cy * (1.0 / f[j]), 0.0, 0.0, 1.0 / f[j]};
            double kc[9], *o = out + 9 * (i * n + j);
            for (int r = 0; r < 3; r++)          /* (K^T C) K, in numpy's order */
                for (int s = 0; s < 3; s++)
                    kc[3 * r + s] = k[r] * c[s] + k[3 + r] * c[3 + s] + k[6 + r] * c[6 + s];
            for (int r = 0; r < 3; r++)
                for (int s = 0; s < 3; s++)
                    o[3 * r + s] = kc[3 * r] * k[s] + kc[3 * r + 1] * k[3 + s] + kc[3 * r + 2] * k[6 + s];
        }
    }
}

void candidates(const double *w, const double *v, const double *radii, long m, long n, double *nrm, double *ctr)
{
    for (long i = 0; i < m; i++)
        for (long j = 0; j < n; j++) {
            long e = i * n + j;
            double l3 = w[3 * e], l2 = w[3 * e + 1], l1 = w[3 * e + 2], den = l1 - l3;
            const double *ve = v + 9 * e;
            /* lambda1 - lambda2 goes slightly negative from rounding for a circle seen head-on */
            double sa = sqrt(fmax((l1 - l2) / den, 0.0)), sb = sqrt(fmax((l2 - l3) / den, 0.0));
            double b[3] = {sb * ve[0], sb * ve[3], sb * ve[6]};
            double p = l3 / l2, q = l1 / l2;
            double z0 = radii[i] * l2 / sqrt(fmax(-l1 * l3, 1e-300));
            for (int s = 0; s < 2; s++) {
                double sign = s == 0 ? 1.0 : -1.0;
                double ac[3] = {sa * ve[2] * sign, sa * ve[5] * sign, sa * ve[8] * sign};
                double side = copysign(1.0, p * ac[2] - q * b[2]);
                double *no = nrm + 3 * (2 * e + s);
                for (int k = 0; k < 3; k++)
                    no[k] = side * (b[k] - ac[k]);
                if (ctr) {
                    double *co = ctr + 3 * (2 * e + s);
                    for (int k = 0; k < 3; k++)
                        co[k] = (side * (p * ac[k] - q * b[k])) * z0;
                }
            }
        }
}
