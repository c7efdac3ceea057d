/* The symmetric eigen-decomposition the pose kernels share (cones.c: each lamp's cone;
 * alignment.c: the quaternion of the weighted alignment), included by each; native.load builds
 * a kernel again when a header it includes changes. */
#ifndef VLP_JACOBI_H
#define VLP_JACOBI_H

#include <math.h>

/* Cyclic Jacobi rotations on the symmetric n x n matrix a (row-major, n <= 4; overwritten: its
 * diagonal ends as the eigenvalues, unsorted) with the eigenvectors accumulated as the columns
 * of e (row-major): quadratic convergence, a handful of sweeps to rounding level, and no
 * library call (a focal search asks for thousands of them). */
static inline void jacobi_eigh(int n, double *a, double *e)
{
    double scale = 0.0;
    for (int r = 0; r < n; r++)
        for (int s = 0; s < n; s++) {
            e[n * r + s] = r == s;
            scale += a[n * r + s] * a[n * r + s];
        }
    for (int sweep = 0; sweep < 32; sweep++) {
        double off = 0.0;
        for (int p = 0; p < n; p++)
            for (int q = p + 1; q < n; q++)
                off += a[n * p + q] * a[n * p + q];
        if (!(off > 1e-40 * scale))          /* (also stops on NaN) */
            break;
        for (int p = 0; p < n; p++)
            for (int q = p + 1; q < n; q++) {
                if (a[n * p + q] == 0.0)
                    continue;
                double theta = (a[n * q + q] - a[n * p + p]) / (2.0 * a[n * p + q]);
                double t = fabs(theta) > 1e150 ? 0.5 / theta
                                               : copysign(1.0, theta) / (fabs(theta) + sqrt(theta * theta + 1.0));
                double c = 1.0 / sqrt(t * t + 1.0), s = t * c;
                for (int r = 0; r < n; r++) {        /* a <- a J (columns p, q) */
                    double arp = a[n * r + p], arq = a[n * r + q];
                    a[n * r + p] = c * arp - s * arq;
                    a[n * r + q] = s * arp + c * arq;
                }
                for (int r = 0; r < n; r++) {        /* a <- J^T a (rows p, q) */
                    double apr = a[n * p + r], aqr = a[n * q + r];
                    a[n * p + r] = c * apr - s * aqr;
                    a[n * q + r] = s * apr + c * aqr;
                }
                a[n * p + q] = a[n * q + p] = 0.0;
                for (int r = 0; r < n; r++) {        /* e <- e J */
                    double erp = e[n * r + p], erq = e[n * r + q];
                    e[n * r + p] = c * erp - s * erq;
                    e[n * r + q] = s * erp + c * erq;
                }
            }
    }
}

#endif
