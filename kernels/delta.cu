// delta.cu: the Jacobi position correction and collision response (lines 12-17 of Algorithm 1).
#include "common.cuh"

// pbf_delta: for every particle i (sorted order), over the step's pairs j (fixed by p0):
//   s_corr_ij = -k (W(p_i - p_j) / W(dq))^n            (E5, only if PBF_TENSILE)
//   dp_i = (m/rho0) [sum_j (lambda_i + lambda_j + s_corr_ij) gradW(p_i - p_j)
//                    + lambda_i * wall_grad_i]                                 (E6 + walls)
//   (the walls and obstacles push with lambda_i alone: wall_terms in common.cuh)
//   dp_i *= omega (PBF_SOLVER_SCALE), / n_i = neighbours + 1 (PBF_SOLVER_AVERAGE)
//                                                       (Macklin et al. 2014, Eq. 11)
//   p_out_i = collide(p_i + dp_i): obstacles in scene order, then the domain box
//   Chebyshev (PBF_CHEBYSHEV), w = solver[PBF_SOLVER_WEIGHT] of pbf_solver_check, w != 1:
//   p_out_i = collide(p_prev_i + w (p_out_i - p_prev_i))                (Wang 2015, Eq. 12)
// Every dp is computed from the same positions p (Jacobi), so p_out must not alias p or p_prev.
// p0, p: [n] real4; start: [n_buckets + 1]; lambdas: [n] real; obstacles: [n_obstacles * 8] real;
// p_out: [n] real4 or null (only dp wanted); delta_out: [n] real4 or null (dp not kept);
// p_prev: [n] real4, the positions of the iteration before, and solver: [PBF_SOLVER_SLOTS]
// double, both only read by a Chebyshev variant with p_out and solver given (null: plain);
// lambda_sum: [n] real or null, lambda_sum_i += lambda_i (PBF_WARM_START: the step's sum).
// Launched with n * PBF_LANES threads (a lane group per particle, common.cuh).
PBF_KERNEL(pbf_delta) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    const real lambda_i = lambdas[i];
    real3 sum = make3(0, 0, 0);
#if PBF_SOLVER_AVERAGE
    real neighbours = 0;
#endif
    for_each_pair(c, p0, start, i, p0[i], [&](int j) {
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
#if PBF_SOLVER_AVERAGE
        neighbours += real(1);
#endif
    });
    sum = group_sum(sum);
#if PBF_SOLVER_AVERAGE
    neighbours = group_sum(neighbours);
#endif
    if (lane_index() != 0) return;
    real wall_rho;
    real3 wall_grad;
    wall_terms(c, obstacles, pi, wall_rho, wall_grad);
    sum += lambda_i * wall_grad;
#if PBF_WARM_START
    if (lambda_sum) lambda_sum[i] += lambda_i;
#endif
    real3 dp = c.volume * sum;
#if PBF_SOLVER_SCALE
    dp = c.solver_omega * dp;
#if PBF_SOLVER_AVERAGE
    dp = (real(1) / (neighbours + real(1))) * dp;
#endif
#endif
    if (delta_out) delta_out[i] = pack4(dp);
    if (!p_out) return;
    real3 out = collide(c, obstacles, pi + dp);
#if PBF_CHEBYSHEV
    const real w = solver ? real(solver[PBF_SOLVER_WEIGHT]) : real(1);
    if (w != real(1)) {
        const real3 before = xyz(p_prev[i]);
        out = collide(c, obstacles, before + w * (out - before));
    }
#endif
    p_out[i] = pack4(out);
}

// pbf_collide: p_out_i = collide(p_i), the collision response alone (a step of zero iterations
// still keeps the walls: Backend.enforce_boundaries).  p, p_out: [n] real4, not aliased.
PBF_KERNEL(pbf_collide) {
    const int i = thread_index();
    if (i >= n) return;
    p_out[i] = pack4(collide(*consts, obstacles, xyz(p[i])));
}
