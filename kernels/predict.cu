// predict.cu: lines 1-4 of Algorithm 1, fused with the first pass of the grid build (docs/design.md §2).
#include "common.cuh"

// pbf_predict: for every particle i (storage order)
//   v_i += dt g                  (external force: gravity)
//   p_i  = x_i + dt v_i          (predicted position)
//   key_i = cell key of p_i;  count[key_i] += 1   (integer atomics: the histogram is exact)
// x, v, p: [n] real4 (xyz used); key: [n] int; count: [n_buckets] int, all zero on entry.
PBF_KERNEL(pbf_predict) {
    const int i = thread_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 xi = xyz(x[i]);
    real3 vi = xyz(v[i]);
    vi += make3(c.dt * c.gravity_x, c.dt * c.gravity_y, c.dt * c.gravity_z);
    const real4 pi = pack4(xi + c.dt * vi);
    v[i] = pack4(vi);
    p[i] = pi;
    const int3 cell = cell_of(c, pi);
    const int k = cell_key(c, cell.x, cell.y, cell.z);
    key[i] = k;
    atomicAdd(count + k, 1);
}

// pbf_cell_keys: the same key and histogram for arbitrary positions (the frame density's own
// neighbour search at x).  pos: [n] real4; key: [n] int; count: [n_buckets] int, zero on entry.
PBF_KERNEL(pbf_cell_keys) {
    const int i = thread_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const int3 cell = cell_of(c, pos[i]);
    const int k = cell_key(c, cell.x, cell.y, cell.z);
    key[i] = k;
    atomicAdd(count + k, 1);
}
