/* The outline self-check's ring levels: see outline_check._ring_levels, which builds this file
 * (receiver/native.py) and documents the rings.
 *
 * gray: the frame, height x width uint8 (byte strides of a row and a column: any view); lut: 256 linearised levels or NULL (the
 * stored values).  Per line k < n (readout line lines[k], d_line[k] from the outline's centre
 * line) and ring j < n_rings (scales[2j], scales[2j+1]: the outline scaled to its near and far
 * bound): the mean level of SAMPLES pixels on each side of the centre, evenly between the
 * bounds, the samples beyond the frame left out (NaN where none is inside) -> out[k n_rings + j].
 * m: the outline's shape (p - c)^T m (p - c) = 1, row-major 2 x 2; axis: 0 if the across
 * coordinate is u (readout along rows), 1 if v.
 *
 * ring_statistics(levels (n x 2: inside, outside ring), n, work (6 n), out (7)): of the lines
 * whose two rings are both in the frame, out = (their number, inside ring's 10th and 90th
 * percentile, outside ring's median on the ON lines and on the OFF lines, inside ring's median
 * and 90th percentile on the ON lines): outline_check.check_outline says which lines are ON.
 */
#include <math.h>

#include "select.h"

#define SAMPLES 4

void ring_levels(const unsigned char *gray, long height, long width, long row_stride, long col_stride,
                 const double *lut, long n, const long *lines, const double *d_line, double centre_across,
                 const double *m, long n_rings, const double *scales, int axis, double *out)
{
    double maa = m[3 * axis], mal = m[1], mll = m[3 * (1 - axis)];
    long size = axis == 0 ? width : height;
    for (long k = 0; k < n; k++) {
        double d = d_line[k], mid = centre_across - (mal / maa) * d;
        double slope = (mal * mal - maa * mll) * d * d;
        for (long j = 0; j < n_rings; j++) {
            double h0 = sqrt(fmax(slope + maa * (scales[2 * j] * scales[2 * j]), 0.0)) / maa;
            double h1 = sqrt(fmax(slope + maa * (scales[2 * j + 1] * scales[2 * j + 1]), 0.0)) / maa;
            double sum = 0.0;
            long count = 0;
            for (int side = -1; side <= 1; side += 2)
                for (int s = 0; s < SAMPLES; s++) {
                    double t = (s + 0.5) / SAMPLES;
                    double across = rint(mid + side * (h0 + t * (h1 - h0)));
                    if (!(across >= 0 && across <= size - 1))
                        continue;
                    long c = (long)across;
                    long row = axis == 0 ? lines[k] : c, col = axis == 0 ? c : lines[k];
                    unsigned char v = gray[row * row_stride + col * col_stride];
                    sum += lut ? lut[v] : (double)v;
                    count++;
                }
            out[k * n_rings + j] = count ? sum / (double)count : NAN;
        }
    }
}

void ring_statistics(const double *levels, long n, double *work, double *out)
{
    double *inner = work, *outer = work + n, *sorted = work + 2 * n;
    double *on_out = work + 3 * n, *off_out = work + 4 * n, *on_in = work + 5 * n;
    long m = 0;
    for (long k = 0; k < n; k++)
        if (isfinite(levels[2 * k]) && isfinite(levels[2 * k + 1])) {
            inner[m] = levels[2 * k];
            outer[m++] = levels[2 * k + 1];
        }
    out[0] = (double)m;
    if (m == 0)
        return;
    for (long k = 0; k < m; k++)            /* (selection reorders) */
        sorted[k] = inner[k];
    double lo = select_kth(sorted, m, (long)(0.1 * (double)(m - 1)));
    double hi = select_kth(sorted, m, (long)(0.9 * (double)(m - 1)));
    double cut = 0.5 * (lo + hi);
    long n_on = 0;
    for (long k = 0; k < m; k++)
        n_on += inner[k] >= cut;
    /* ON lines' outside levels first, then the OFF lines' (all lines ON: the OFF set is them too) */
    long a = 0, b = 0;
    for (long k = 0; k < m; k++) {
        if (inner[k] >= cut) {
            on_out[a] = outer[k];
            on_in[a++] = inner[k];
        }
        if (inner[k] < cut || n_on == m)
            off_out[b++] = outer[k];
    }
    out[1] = lo;
    out[2] = hi;
    out[3] = median(on_out, a);
    out[4] = median(off_out, b);
    out[5] = median(on_in, a);
    out[6] = select_kth(on_in, a, (long)(0.9 * (double)(a - 1)));
}
