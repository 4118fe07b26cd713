// commit.cu: x = p (line 23 of Algorithm 1).
#include "common.cuh"

// pbf_commit: x_i = p_i.  x, p: [n] real4.
extern "C" __global__ void __launch_bounds__(PBF_BLOCK)
pbf_commit(int n, real4* __restrict__ x, const real4* __restrict__ p) {
    const int i = thread_index();
    if (i < n) x[i] = p[i];
}
