// grid.cu: the sorted uniform grid (docs/design.md §2): a counting sort of particles by cell key.
//
// Pass 1 (pbf_predict / pbf_cell_keys): key per particle and a histogram count[key].
// Pass 2 (pbf_scan_*): start = exclusive prefix sum of count, start[n_buckets] = n.
// Pass 3 (pbf_scatter): each particle takes a slot in its cell's range (order inside the range
//         depends on atomics) and decrements count back to zero for the next step.
// Pass 4 (pbf_rank): inside each cell's range, particles are re-ordered by their original id,
//         so the sorted order is a pure function of the positions: deterministic, and a step
//         gives the same bits whatever order the particles were stored in (resume, frames).
// Pass 5 (pbf_gather): particle data reordered into sorted order, neighbours close in memory.
// No capacity anywhere: a cell may hold every particle (pbf_rank is then O(n) per particle).
// The scan's tile sizes (PBF_SCAN_THREADS, PBF_SCAN_ITEMS, PBF_SCAN_TILE) are generated from
// pbfcli/backends/abi.py, which the host's launches read too.
#include "common.cuh"

// Exclusive scan of one int per thread across the block; *total gets the block's sum.
// shared: [33] ints. Every thread of the block must call it.
__device__ __forceinline__ int block_exclusive_scan(int value, int* shared, int* total) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, warps = blockDim.x >> 5;
    int incl = value;
    for (int o = 1; o < 32; o <<= 1) {
        const int t = __shfl_up_sync(0xffffffffu, incl, o);
        if (lane >= o) incl += t;
    }
    if (lane == 31) shared[warp] = incl;
    __syncthreads();
    if (warp == 0) {
        const int s = lane < warps ? shared[lane] : 0;
        int si = s;
        for (int o = 1; o < 32; o <<= 1) {
            const int t = __shfl_up_sync(0xffffffffu, si, o);
            if (lane >= o) si += t;
        }
        if (lane < warps) shared[lane] = si - s;
        if (lane == warps - 1) shared[32] = si;
    }
    __syncthreads();
    const int out = incl - value + shared[warp];
    *total = shared[32];
    __syncthreads();  // shared may be reused by the caller's next call
    return out;
}

// pbf_scan_tiles: start[k] = sum of count[k'] for k' < k within the tile of PBF_SCAN_TILE keys;
// tile_sums[t] = the tile's total.  count: [m] int; start: [m + 1] int; tile_sums: [tiles] int.
PBF_KERNEL(pbf_scan_tiles) {
    __shared__ int shared[33];
    const int base = blockIdx.x * PBF_SCAN_TILE + threadIdx.x * PBF_SCAN_ITEMS;
    int items[PBF_SCAN_ITEMS];
    int sum = 0;
#pragma unroll
    for (int k = 0; k < PBF_SCAN_ITEMS; ++k) {
        items[k] = base + k < m ? count[base + k] : 0;
        sum += items[k];
    }
    int total;
    int running = block_exclusive_scan(sum, shared, &total);
#pragma unroll
    for (int k = 0; k < PBF_SCAN_ITEMS; ++k) {
        if (base + k < m) start[base + k] = running;
        running += items[k];
    }
    if (threadIdx.x == 0) tile_sums[blockIdx.x] = total;
}

// pbf_scan_totals: one block; tile_sums becomes its own exclusive prefix sum, start[m] = total.
PBF_KERNEL(pbf_scan_totals) {
    __shared__ int shared[33];
    int carry = 0;
    for (int b = 0; b < tiles; b += PBF_SCAN_THREADS) {
        const int t = b + threadIdx.x;
        const int value = t < tiles ? tile_sums[t] : 0;
        int total;
        const int excl = block_exclusive_scan(value, shared, &total);
        if (t < tiles) tile_sums[t] = carry + excl;
        carry += total;
    }
    if (threadIdx.x == 0) start[m] = carry;
}

// pbf_scan_add: start[k] += tile_sums[k / PBF_SCAN_TILE] for k < m.
PBF_KERNEL(pbf_scan_add) {
    const int k = thread_index();
    if (k < m) start[k] += tile_sums[k / PBF_SCAN_TILE];
}

// pbf_scatter: unsorted[start[key_i] + slot] = i, slot from an atomic decrement of count[key_i]
// (which leaves count all zero again).  key: [n]; count: [n_buckets]; start: [n_buckets + 1];
// unsorted: [n] int (storage indices grouped by cell, any order inside a cell).
PBF_KERNEL(pbf_scatter) {
    const int i = thread_index();
    if (i >= n) return;
    const int k = key[i];
    const int slot = atomicSub(count + k, 1) - 1;
    unsorted[start[k] + slot] = i;
}

// pbf_rank: order[start[k] + r] = i where r = number of particles of cell k with a smaller
// original id (ids are unique): a stable sort by (cell key, id).  One thread per slot.
// key, id: [n] (storage order); unsorted, order: [n] int.
PBF_KERNEL(pbf_rank) {
    const int s = thread_index();
    if (s >= n) return;
    const int i = unsorted[s];
    const int k = key[i];
    const int my_id = id[i];
    const int b = start[k], e = start[k + 1];
    int rank = 0;
    for (int t = b; t < e; ++t) rank += id[unsorted[t]] < my_id;
    order[b + rank] = i;
}

// pbf_gather: sorted copies, t = sorted slot, s = order[t]:
//   x_out[t] = x[s]; v_out[t] = v[s]; p0_out[t] = p[s]; id_out[t] = id[s]
// x, v, p, *_out: [n] real4; order, id, id_out: [n] int.
PBF_KERNEL(pbf_gather) {
    const int t = thread_index();
    if (t >= n) return;
    const int s = order[t];
    x_out[t] = x[s];
    v_out[t] = v[s];
    p0_out[t] = p[s];
    id_out[t] = id[s];
}

// pbf_gather_positions: pos_out[t] = pos[order[t]], id_out[t] = id[order[t]] (frame density).
PBF_KERNEL(pbf_gather_positions) {
    const int t = thread_index();
    if (t >= n) return;
    const int s = order[t];
    pos_out[t] = pos[s];
    id_out[t] = id[s];
}
