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
    for_each_pair(c, p0, start, i, p0[i], [&](int j) {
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

#if PBF_CHEBYSHEV
// ---- the Chebyshev iteration's residual and weight (pbfcli/solver.py defines the scheme)
// r = sum_i max(rho_i / rho0 - 1, 0), the unilateral constraint's L1 norm, summed in double in a
// fixed order (no atomics): pbf_residual_parts adds about PBF_RESIDUAL_CHUNK particles a thread,
// pbf_sum_parts chunks of those partial sums until at most PBF_RESIDUAL_CHUNK are left, and
// pbf_solver_check adds the rest.

// pbf_residual_parts: parts_out[t] = sum of max(C_i, 0) over i = t, t + parts, t + 2 parts, ...
// (strided, so that a warp's loads are contiguous), i < n.
// rho: [n] real (of the last pbf_lambda); parts_out: [parts] double, parts = ceil(n / CHUNK).
PBF_KERNEL(pbf_residual_parts) {
    const int t = thread_index();
    if (t >= parts) return;
    const PbfConsts& c = *consts;
    const double inv_rest = 1.0 / double(c.rest_density);
    double sum = 0;
    for (int i = t; i < n; i += parts) {
        const double excess = double(rho[i]) * inv_rest - 1.0;
        sum += excess > 0 ? excess : 0.0;
    }
    parts_out[t] = sum;
}

// pbf_sum_parts: parts_out[t] = sum of parts[t * CHUNK .. min(n_parts, (t + 1) * CHUNK)).
// parts: [n_parts] double; parts_out: [outputs] double, outputs = ceil(n_parts / CHUNK).
PBF_KERNEL(pbf_sum_parts) {
    const int t = thread_index();
    if (t >= outputs) return;
    const int end = min(n_parts, (t + 1) * PBF_RESIDUAL_CHUNK);
    double sum = 0;
    for (int k = t * PBF_RESIDUAL_CHUNK; k < end; ++k) sum += parts[k];
    parts_out[t] = sum;
}

// pbf_solver_check: one thread. r_k = sum of parts[0 .. n_parts); then the weight w of iteration
// k = `iteration` (0-based) into solver[PBF_SOLVER_WEIGHT], for pbf_delta:
//   k < delay: w = 1 (plain); rho auto: rho = max of r_k / r_{k-1} over 1 <= k <= delay;
//   k = delay: w = 2 / (2 - rho^2); k > delay: w = 4 / (4 - rho^2 w_prev)      (Wang 2015, 12)
//   auto rho: capped at cheb_rho_max, 0 (no acceleration) when the ratio reached 1;
//   safeguard: r_k > r_{k-1} after an accelerated iteration: w = 1 for the rest of the step,
//   solver[PBF_SOLVER_FALLBACKS] += 1.
// The same logic as pbfcli.solver.ChebyshevSchedule.weight.
// parts: [n_parts] double; solver: [PBF_SOLVER_SLOTS] double, kept from iteration to iteration.
PBF_KERNEL(pbf_solver_check) {
    if (thread_index() != 0) return;
    const PbfConsts& c = *consts;
    double r = 0;
    for (int k = 0; k < n_parts; ++k) r += parts[k];
    double* s = solver;
    if (iteration == 0) {
        s[PBF_SOLVER_PLAIN] = 0;
        s[PBF_SOLVER_RHO] = 0;
        s[PBF_SOLVER_WEIGHT] = 1;
    } else {
        const double previous = s[PBF_SOLVER_RESIDUAL];
        const double ratio = previous > 0 ? r / previous : 0.0;
        if (iteration <= c.cheb_delay && c.cheb_rho < 0)
            s[PBF_SOLVER_RHO] = ratio > s[PBF_SOLVER_RHO] ? ratio : s[PBF_SOLVER_RHO];
        if (s[PBF_SOLVER_WEIGHT] != 1.0 && r > previous && s[PBF_SOLVER_PLAIN] == 0) {
            s[PBF_SOLVER_PLAIN] = 1;
            s[PBF_SOLVER_FALLBACKS] += 1;
        }
    }
    s[PBF_SOLVER_RESIDUAL] = r;
    double w = 1.0;
    if (iteration >= c.cheb_delay && s[PBF_SOLVER_PLAIN] == 0) {
        double rho = c.cheb_rho;
        if (rho < 0) {
            const double measured = s[PBF_SOLVER_RHO];
            rho = measured < 1.0 ? (measured < c.cheb_rho_max ? measured : c.cheb_rho_max) : 0.0;
        }
        if (rho > 0) {
            const double r2 = rho * rho;
            w = iteration == c.cheb_delay ? 2.0 / (2.0 - r2)
                                          : 4.0 / (4.0 - r2 * s[PBF_SOLVER_WEIGHT]);
        }
    }
    s[PBF_SOLVER_WEIGHT] = w;
}
#endif

#if PBF_WARM_START
// pbf_gather_lambda: the previous step's summed lambda into this step's sorted order, and the sum
// restarted: t = sorted slot, s = order[t] (as pbf_gather):
//   lambda_out[t] = lambda_sum[s]; lambda_sum[s] = 0   (order is a permutation: no race)
// order: [n] int; lambda_sum: [n] real (storage order of the previous step); lambda_out: [n] real.
PBF_KERNEL(pbf_gather_lambda) {
    const int t = thread_index();
    if (t >= n) return;
    const int s = order[t];
    lambda_out[t] = lambda_sum[s];
    lambda_sum[s] = real(0);
}
#endif
