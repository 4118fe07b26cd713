// vorticity.cu: vorticity confinement (E7), applied as a velocity change dt f (line 22).
// Compiled only into variants with PBF_VORTICITY: a scene without it has no such kernels.
#include "common.cuh"
#if PBF_VORTICITY

// pbf_vorticity_omega: omega_i = (m/rho0) sum_j gradW(p_i - p_j) x (v_j - v_i)     (E7)
// omega_out.w = |omega_i|.  p0, p, v, omega_out: [n] real4; start: [n_buckets + 1].
// Both vorticity kernels are launched with n * PBF_LANES threads (common.cuh).
PBF_KERNEL(pbf_vorticity_omega) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    const real3 vi = xyz(v[i]);
    real3 sum = make3(0, 0, 0);
    for_each_pair(c, p0, start, i, p0[i], [&](int j) {
        const real3 d = pi - xyz(p[j]);
        sum += cross(spiky_grad(c, d, dot(d, d)), xyz(v[j]) - vi);
    });
    sum = group_sum(sum);
    if (lane_index() != 0) return;
    const real3 omega = c.volume * sum;
    real4 out = pack4(omega);
    out.w = sqrt(dot(omega, omega));
    omega_out[i] = out;
}

// pbf_vorticity_apply: eta_i = (m/rho0) sum_j (|omega_j| - |omega_i|) gradW(p_i - p_j)
//   (the SPH difference form of grad |omega|); N = eta / |eta| (no force where |eta| is 0,
//   i.e. below 1e-12 max(1, |omega_i|)); v_i += dt eps (N x omega_i)                  (E7)
//   then |v_i| limited to speed_limit = h / dt
// omega: [n] real4 from pbf_vorticity_omega; v: [n] real4, updated in place (only v_i is read).
PBF_KERNEL(pbf_vorticity_apply) {
    const int i = particle_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    const real4 omega_i = omega[i];
    real3 sum = make3(0, 0, 0);
    for_each_pair(c, p0, start, i, p0[i], [&](int j) {
        const real3 d = pi - xyz(p[j]);
        sum += (omega[j].w - omega_i.w) * spiky_grad(c, d, dot(d, d));
    });
    sum = group_sum(sum);
    if (lane_index() != 0) return;
    const real3 eta = c.volume * sum;
    const real eta_len = sqrt(dot(eta, eta));
    const real floor_mag = omega_i.w > real(1) ? omega_i.w : real(1);
    real3 vi = xyz(v[i]);
    if (eta_len > c.eta_floor * floor_mag) {
        const real3 direction = make3(eta.x / eta_len, eta.y / eta_len, eta.z / eta_len);
        vi = vi + c.vort_scale * cross(direction, xyz(omega_i));
    }
    v[i] = pack4(limit_speed(c.speed_limit, vi));
}

#endif  // PBF_VORTICITY
