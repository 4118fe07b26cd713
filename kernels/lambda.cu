// lambda.cu: the density constraint's Lagrange multiplier (lines 9-11 of Algorithm 1).
#include "common.cuh"

// pbf_lambda: for every particle i (sorted order), over the step's pairs j (fixed by p0):
//   rho_i    = m (W(0) + sum_j W(p_i - p_j))                                   (E1, K1)
//   C_i      = max(rho_i / rho0 - 1, 0)                                        (E2, unilateral)
//   grad_i   = (m/rho0) sum_j gradW(p_i - p_j);  grad_j = -(m/rho0) gradW(p_i - p_j)  (E3, K2)
//   lambda_i = -C_i / (|grad_i|^2 + sum_j |grad_j|^2 + eps)                     (E4)
// Walls and obstacles add the density and own-gradient of fluid continued beyond them
// (wall_terms in common.cuh, as NumpyBackend._wall_terms).
// p0: [n] real4 predicted positions (pair set); p: [n] real4 current positions;
// start: [n_buckets + 1] int cell ranges; lambda_out, rho_out: [n] real.
// Launched with n * PBF_LANES threads (a lane group per particle, common.cuh).
PBF_KERNEL(pbf_lambda) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    real w_sum = 0, grad_sq = 0;
    real3 grad_i = make3(0, 0, 0);
    for_each_step_pair(c, p0, start, neighbors, neighbor_count, n, i, [&](int j) {
        const real3 d = pi - xyz(p[j]);
        const real r2 = dot(d, d);
        w_sum += poly6(c, r2);
        const real3 g = spiky_grad(c, d, r2);
        grad_i += g;
        grad_sq += dot(g, g);
    });
    w_sum = group_sum(w_sum);
    grad_sq = group_sum(grad_sq);
    grad_i = group_sum(grad_i);
    if (lane_index() != 0) return;
    real wall_rho;
    real3 wall_grad;
    wall_terms(c, obstacles, pi, wall_rho, wall_grad);
    grad_i += wall_grad;  // the wall does not move: it adds to i's own gradient only
    const real rho = c.mass * (c.w_self + w_sum) + wall_rho;
    real constraint = rho / c.rest_density - real(1);
    constraint = constraint > real(0) ? constraint : real(0);
    const real denom = c.volume * c.volume * (dot(grad_i, grad_i) + grad_sq);
    rho_out[i] = rho;
    lambda_out[i] = -constraint / (denom + c.relaxation);
}
