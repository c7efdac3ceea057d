/* Order statistics for the image kernels (edges.c, rings.c), included by each; native.load
 * builds a kernel again when a header it includes changes. */
#ifndef VLP_SELECT_H
#define VLP_SELECT_H

/* The k-th smallest of v[0..m) (Hoare's selection: v is reordered so that v[k] is it, with
 * nothing larger before it and nothing smaller after).  No NaN in v. */
static double select_kth(double *v, long m, long k)
{
    long lo = 0, hi = m - 1;
    while (lo < hi) {
        double pivot = v[lo + (hi - lo) / 2];
        long i = lo, j = hi;
        while (i <= j) {
            while (v[i] < pivot)
                i++;
            while (v[j] > pivot)
                j--;
            if (i <= j) {
                double t = v[i];
                v[i++] = v[j];
                v[j--] = t;
            }
        }
        if (k <= j)
            hi = j;
        else if (k >= i)
            lo = i;
        else
            break;
    }
    return v[k];
}

static double median(double *v, long m)    /* reorders v */
{
    double upper = select_kth(v, m, m / 2);
    if (m % 2)
        return upper;
    double lower = v[0];                    /* the largest of the lower half */
    for (long i = 1; i < m / 2; i++)
        lower = v[i] > lower ? v[i] : lower;
    return 0.5 * (lower + upper);
}

#endif
