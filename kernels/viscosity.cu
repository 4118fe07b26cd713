// viscosity.cu: XSPH viscosity (E8, line 22). Compiled only into variants with PBF_VISCOSITY.
#include "common.cuh"
#if PBF_VISCOSITY

// pbf_viscosity: v_out_i = v_i + c (m/rho0) sum_j (v_j - v_i) W(p_i - p_j)            (E8)
//   then |v_out_i| limited to speed_limit = h / dt
// p0, p, v, v_out: [n] real4 (v_out must not alias v); start: [n_buckets + 1].
// Launched with n * PBF_LANES threads (a lane group per particle, common.cuh).
PBF_KERNEL(pbf_viscosity) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    const real3 vi = xyz(v[i]);
    real3 sum = make3(0, 0, 0);
    for_each_pair(c, p0, start, i, p0[i], [&](int j) {
        const real3 d = pi - xyz(p[j]);
        sum += poly6(c, dot(d, d)) * (xyz(v[j]) - vi);
    });
    sum = group_sum(sum);
    if (lane_index() != 0) return;
    v_out[i] = pack4(limit_speed(c.speed_limit, vi + c.xsph_scale * sum));
}

#endif  // PBF_VISCOSITY
