// density.cu: rho at arbitrary positions, for the frames (Backend.frame_density).
#include "common.cuh"

// pbf_density: rho_i = m (W(0) + sum_{j: |x_i - x_j| <= h} W(x_i - x_j)) + walls  (E1, K1)
// pos: [n] real4 positions in the sorted order of their own grid (start: [n_buckets + 1]);
// rho_out: [n] real, same order. Launched with n * PBF_LANES threads (common.cuh).
PBF_KERNEL(pbf_density) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real4 xi4 = pos[i];
    const real3 xi = xyz(xi4);
    real w_sum = 0;
    for_each_pair(c, pos, start, i, xi4, [&](int j) {
        const real3 d = xi - xyz(pos[j]);
        w_sum += poly6(c, dot(d, d));
    });
    w_sum = group_sum(w_sum);
    if (lane_index() != 0) return;
    real wall_rho;
    real3 wall_grad;
    wall_terms(c, obstacles, xi, wall_rho, wall_grad);
    rho_out[i] = c.mass * (c.w_self + w_sum) + wall_rho;
}
