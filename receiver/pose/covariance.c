/* The covariance s^2 (J^T J)^-1 from J's QR factor: see refine.covariance, which builds this
 * file (receiver/native.py) and says why QR.
 *
 * covariance(jac (n x k, row-major), n >= k, k, s2, out (k x k), work (n x k)): Householder
 * QR of J, R's diagonal floored at 1e-13 of its largest, then s^2 R^-1 R^-T.
 */
#include <math.h>
#include <string.h>

void covariance(const double *jac, long n, long k, double s2, double *out, double *a)
{
    memcpy(a, jac, sizeof(double) * (size_t)(n * k));
    for (long j = 0; j < k; j++) {              /* column j of a becomes R's */
        double norm = 0.0;
        for (long i = j; i < n; i++)
            norm += a[i * k + j] * a[i * k + j];
        norm = sqrt(norm);
        if (norm == 0.0)
            continue;
        double alpha = a[j * k + j] > 0 ? -norm : norm;
        double v0 = a[j * k + j] - alpha, vv = v0 * v0;
        for (long i = j + 1; i < n; i++)
            vv += a[i * k + j] * a[i * k + j];
        for (long c = j + 1; c < k && vv > 0; c++) {     /* a -= 2 v (v^T a) / (v^T v) */
            double s = v0 * a[j * k + c];
            for (long i = j + 1; i < n; i++)
                s += a[i * k + j] * a[i * k + c];
            s *= 2.0 / vv;
            a[j * k + c] -= s * v0;
            for (long i = j + 1; i < n; i++)
                a[i * k + c] -= s * a[i * k + j];
        }
        a[j * k + j] = alpha;
    }
    double largest = 1e-300;
    for (long j = 0; j < k; j++)
        largest = fmax(largest, fabs(a[j * k + j]));
    for (long j = 0; j < k; j++)
        if (fabs(a[j * k + j]) < 1e-13 * largest)
            a[j * k + j] = 1e-13 * largest;
    /* R^-1 (upper triangular), column by column from the diagonal up, into out */
    for (long c = 0; c < k; c++)
        for (long r = 0; r < k; r++)
            out[r * k + c] = 0.0;
    for (long c = 0; c < k; c++) {
        out[c * k + c] = 1.0 / a[c * k + c];
        for (long r = c - 1; r >= 0; r--) {
            double s = 0.0;
            for (long l = r + 1; l <= c; l++)
                s += a[r * k + l] * out[l * k + c];
            out[r * k + c] = -s / a[r * k + r];
        }
    }
    /* s^2 R^-1 R^-T, into a's first k x k (R is no longer needed), then back to out */
    for (long r = 0; r < k; r++)
        for (long c = 0; c < k; c++) {
            double s = 0.0;
            for (long l = (r > c ? r : c); l < k; l++)
                s += out[r * k + l] * out[c * k + l];
            a[r * k + c] = s2 * s;
        }
    memcpy(out, a, sizeof(double) * (size_t)(k * k));
}
