/* The Sampson distance, shared by the kernels that need it (geometry/sampson.c, which
 * geometry.conic.sampson_distance builds; image/conic_fit.c's inliers); native.load builds a
 * kernel again when a header it includes changes. */
#ifndef VLP_SAMPSON_H
#define VLP_SAMPSON_H

#include <math.h>

/* Signed Sampson distances (px, negative inside) of n points (n x 2) to the conic q (9):
 * p^T q p / (2 |(p^T q)_{0,1}|), p = (x, y, 1). */
static void sampson_distances(const double *q, const double *pts, long n, double *out)
{
    for (long i = 0; i < n; i++) {
        double x = pts[2 * i], y = pts[2 * i + 1];
        double q0 = x * q[0] + y * q[3] + q[6], q1 = x * q[1] + y * q[4] + q[7], q2 = x * q[2] + y * q[5] + q[8];
        out[i] = (q0 * x + q1 * y + q2) / (2.0 * hypot(q0, q1));
    }
}

#endif
