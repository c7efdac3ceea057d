/* A lamp's edge points summarised by their Sampson least-squares ellipse: see
 * refine.summarise_edge_points, which builds this file (receiver/native.py) and
 * documents the model.
 *
 * summarise(pts (n x 2), n, conic (9), g (5), R (25, row-major upper triangular), own (n),
 * jac (5 n scratch)): 0, or -1 if the points' normal matrix is not positive definite.
 * conics_from_coordinates(g (n x 5), n, out (n x 9)): refine.conics_from_coordinates.
 */
#include <math.h>

/* Entries c (C00, C01, C11, C02, C12, C22) of the conic of ellipse coordinates g and their
 * derivatives dc (5 x 6), row i = dc / dg_i (refine._conic_entries_and_derivatives). */
static void entries_and_derivatives(const double g[5], double c[6], double dc[5][6])
{
    double cu = g[0], cv = g[1], m11 = g[2], m12 = g[3], m22 = g[4];
    double det = m11 * m22 - m12 * m12;
    double a00 = m22 / det, a01 = -m12 / det, a11 = m11 / det;
    double ac0 = a00 * cu + a01 * cv, ac1 = a01 * cu + a11 * cv;
    double r0[6] = {0.0, 0.0, 0.0, -a00, -a01, 2.0 * ac0}, r1[6] = {0.0, 0.0, 0.0, -a01, -a11, 2.0 * ac1};
    for (int j = 0; j < 6; j++) {
        dc[0][j] = r0[j];
        dc[1][j] = r1[j];
    }
    double d[3][3] = {{-a00 * a00, -a00 * a01, -a01 * a01},
                      {-2.0 * a00 * a01, -(a00 * a11 + a01 * a01), -2.0 * a01 * a11},
                      {-a01 * a01, -a01 * a11, -a11 * a11}};
    for (int k = 0; k < 3; k++) {
        double d00 = d[k][0], d01 = d[k][1], d11 = d[k][2];
        double dac0 = d00 * cu + d01 * cv, dac1 = d01 * cu + d11 * cv;
        double row[6] = {d00, d01, d11, -dac0, -dac1, cu * dac0 + cv * dac1};
        for (int j = 0; j < 6; j++)
            dc[2 + k][j] = row[j];
    }
    double e[6] = {a00, a01, a11, -ac0, -ac1, cu * ac0 + cv * ac1 - 1.0};
    for (int j = 0; j < 6; j++)
        c[j] = e[j];
}

void conics_from_coordinates(const double *g, long n, double *out)
{
    for (long i = 0; i < n; i++) {
        double c[6], dc[5][6], *o = out + 9 * i;
        entries_and_derivatives(g + 5 * i, c, dc);
        o[0] = c[0], o[1] = o[3] = c[1], o[4] = c[2];
        o[2] = o[6] = c[3], o[5] = o[7] = c[4], o[8] = c[5];
    }
}

int summarise(const double *pts, long n, const double *q, double *g_out, double *R, double *own, double *jac)
{
    /* the ellipse coordinates of the conic (refine.ellipse_coordinates) */
    double a11 = q[0], a12 = q[1], a22 = q[4], b1 = q[2], b2 = q[5], f = q[8];
    double det = a11 * a22 - a12 * a12;
    double cu = (a12 * b2 - a22 * b1) / det, cv = (a12 * b1 - a11 * b2) / det;
    double k = -(cu * b1 + cv * b2) - f;
    double g[5] = {cu, cv, k * a22 / det, -k * a12 / det, k * a11 / det};
    double c[6], dc[5][6], normal[5][5] = {{0}}, rhs[5] = {0};
    entries_and_derivatives(g, c, dc);
    for (long i = 0; i < n; i++) {
        double u = pts[2 * i], v = pts[2 * i + 1];
        double design[6] = {u * u, 2.0 * u * v, v * v, 2.0 * u, 2.0 * v, 1.0};
        double grad = 2.0 * hypot(c[0] * u + c[1] * v + c[3], c[1] * u + c[2] * v + c[4]);
        double alg = 0.0;
        for (int j = 0; j < 6; j++)
            alg += design[j] * c[j];
        own[i] = alg / grad;
        double *row = jac + 5 * i;
        for (int a = 0; a < 5; a++) {
            double s = 0.0;
            for (int j = 0; j < 6; j++)
                s += (design[j] / grad) * dc[a][j];
            row[a] = s;
        }
        for (int a = 0; a < 5; a++) {
            rhs[a] += row[a] * own[i];
            for (int b = 0; b < 5; b++)
                normal[a][b] += row[a] * row[b];
        }
    }
    /* Cholesky: normal = L L^T, R = L^T */
    double L[5][5] = {{0}};
    for (int a = 0; a < 5; a++)
        for (int b = 0; b <= a; b++) {
            double s = normal[a][b];
            for (int j = 0; j < b; j++)
                s -= L[a][j] * L[b][j];
            if (a == b) {
                if (!(s > 0))
                    return -1;
                L[a][a] = sqrt(s);
            } else {
                L[a][b] = s / L[b][b];
            }
        }
    /* the Gauss-Newton step: normal step = -rhs */
    double y[5], step[5];
    for (int a = 0; a < 5; a++) {
        double s = rhs[a];
        for (int j = 0; j < a; j++)
            s -= L[a][j] * y[j];
        y[a] = s / L[a][a];
    }
    for (int a = 4; a >= 0; a--) {
        double s = y[a];
        for (int j = a + 1; j < 5; j++)
            s -= L[j][a] * step[j];
        step[a] = s / L[a][a];
    }
    for (int a = 0; a < 5; a++) {
        step[a] = -step[a];
        g_out[a] = g[a] + step[a];
        for (int b = 0; b < 5; b++)
            R[5 * a + b] = b >= a ? L[b][a] : 0.0;
    }
    for (long i = 0; i < n; i++) {
        double s = 0.0;
        for (int a = 0; a < 5; a++)
            s += jac[5 * i + a] * step[a];
        own[i] += s;
    }
    return 0;
}
