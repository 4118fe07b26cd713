// delta.cu: the Jacobi position correction and collision response (lines 12-17 of Algorithm 1).
#include "common.cuh"

// pbf_delta: for every particle i (sorted order), over the step's pairs j (fixed by p0):
//   s_corr_ij = -k (W(p_i - p_j) / W(dq))^n            (E5, only if PBF_TENSILE)
//   dp_i = (m/rho0) [sum_j (lambda_i + lambda_j + s_corr_ij) gradW(p_i - p_j)
//                    + lambda_i * wall_grad_i]                                 (E6 + walls)
//   (the walls and obstacles push with lambda_i alone: wall_terms in common.cuh)
//   p_out_i = collide(p_i + dp_i): obstacles in scene order, then the domain box
// Every dp is computed from the same positions p (Jacobi), so p_out must not alias p.
// p0, p: [n] real4; start: [n_buckets + 1]; lambdas: [n] real; obstacles: [n_obstacles * 8] real;
// p_out: [n] real4 or null (only dp wanted); delta_out: [n] real4 or null (dp not kept).
// Launched with n * PBF_LANES threads (a lane group per particle, common.cuh).
PBF_KERNEL(pbf_delta) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    const real lambda_i = lambdas[i];
    real3 sum = make3(0, 0, 0);
    for_each_step_pair(c, p0, start, neighbors, neighbor_count, n, i, [&](int j) {
        const real3 d = pi - xyz(p[j]);
        const real r2 = dot(d, d);
        real weight = lambda_i + lambdas[j];
#if PBF_TENSILE
        const real ratio = poly6(c, r2) * c.tensile_inv_wdq;
        real power = real(1);
        for (int k = 0; k < c.tensile_n; ++k) power *= ratio;
        weight += -c.tensile_k * power;
#endif
        sum += weight * spiky_grad(c, d, r2);
    });
    sum = group_sum(sum);
    if (lane_index() != 0) return;
    real wall_rho;
    real3 wall_grad;
    wall_terms(c, obstacles, pi, wall_rho, wall_grad);
    sum += lambda_i * wall_grad;
    const real3 dp = c.volume * sum;
    if (delta_out) delta_out[i] = pack4(dp);
    if (p_out) p_out[i] = pack4(collide(c, obstacles, pi + dp));
}

// pbf_collide: p_out_i = collide(p_i), the collision response alone (a step of zero iterations
// still keeps the walls: Backend.enforce_boundaries).  p, p_out: [n] real4, not aliased.
PBF_KERNEL(pbf_collide) {
    const int i = thread_index();
    if (i >= n) return;
    p_out[i] = pack4(collide(*consts, obstacles, xyz(p[i])));
}
