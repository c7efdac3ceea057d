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
 */
#include <math.h>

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
