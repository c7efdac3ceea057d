/* geometry.conic.sampson_distance (sampson.h), built by receiver/native.py. */
#include "sampson.h"

void sampson(const double *q, const double *pts, long n, double *out)
{
    sampson_distances(q, pts, n, out);
}
