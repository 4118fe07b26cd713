// commit.cu: x = p (line 23 of Algorithm 1).
#include "common.cuh"

// pbf_commit: x_i = p_i.  x, p: [n] real4.
PBF_KERNEL(pbf_commit) {
    const int i = thread_index();
    if (i < n) x[i] = p[i];
}
