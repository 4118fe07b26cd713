// frame.cu: one output frame for the host, so that only what is written crosses the bus.
#include "common.cuh"

// pbf_frame_export: the state and the frame density in original particle order, compact rows.
//   x, v: [n] real4 in storage order, id: the original index of each storage slot;
//   rho: [n] frame density in its own sorted order, rho_id: the original index of its slots.
//   state_out: [n*3] x exactly (solver coordinates, the resume state);
//   world_out: [n*3] x + domain.min, added in double and rounded once (what the host would do);
//   velocity_out: [n*3] v; density_out: [n] rho.
PBF_KERNEL(pbf_frame_export) {
    const int i = thread_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real4 p = x[i];
    const real4 u = v[i];
    const long long row = 3LL * id[i];
    state_out[row] = p.x;
    state_out[row + 1] = p.y;
    state_out[row + 2] = p.z;
    world_out[row] = (real)((double)p.x + c.origin_x);
    world_out[row + 1] = (real)((double)p.y + c.origin_y);
    world_out[row + 2] = (real)((double)p.z + c.origin_z);
    velocity_out[row] = u.x;
    velocity_out[row + 1] = u.y;
    velocity_out[row + 2] = u.z;
    density_out[rho_id[i]] = rho[i];
}

// pbf_frame_sums: the frame's metric sums (pbfcli/metrics.py FRAME_SUMS), one row per thread.
// Thread t sums particles t, t + threads, t + 2 threads, ... in that order, in double: the rows,
// and so the host's total, are the same on every run. x, v: [n] real4; rho: [n] frame density
// (any order: every column is a sum or a max over all particles); sums_out: [threads] rows.
PBF_KERNEL(pbf_frame_sums) {
    const int t = thread_index();
    if (t >= threads) return;
    const PbfConsts& c = *consts;
    double excess_sum = 0.0, excess_count = 0.0, excess_max = 0.0;
    double speed2_sum = 0.0, speed2_max = 0.0, sx = 0.0, sy = 0.0, sz = 0.0;
    double outside = 0.0, nonfinite = 0.0, at_speed_limit = 0.0;
    for (int i = t; i < n; i += threads) {
        const double excess = (double)rho[i] / c.rest_density_exact - 1.0;
        if (excess > 0.0) {
            excess_sum += excess;
            excess_count += 1.0;
            excess_max = excess > excess_max ? excess : excess_max;
        }
        const real4 p = x[i];
        const real4 u = v[i];
        const double ux = u.x, uy = u.y, uz = u.z;
        const double speed2 = ux * ux + uy * uy + uz * uz;
        speed2_sum += speed2;
        speed2_max = speed2 > speed2_max ? speed2 : speed2_max;
        if (speed2 >= c.limited_speed2) at_speed_limit += 1.0;
        sx += (double)p.x;
        sy += (double)p.y;
        sz += (double)p.z;
        const bool finite_x = isfinite(p.x) && isfinite(p.y) && isfinite(p.z);
        const bool finite_v = isfinite(u.x) && isfinite(u.y) && isfinite(u.z);
        if (!finite_x || p.x < real(0) || p.y < real(0) || p.z < real(0) ||
            p.x > c.upper_x || p.y > c.upper_y || p.z > c.upper_z)
            outside += 1.0;
        if (!(finite_x && finite_v)) nonfinite += 1.0;
    }
    double* row = sums_out + (long long)t * PBF_FRAME_SUMS;
    row[PBF_SUM_EXCESS_SUM] = excess_sum;
    row[PBF_SUM_EXCESS_COUNT] = excess_count;
    row[PBF_SUM_EXCESS_MAX] = excess_max;
    row[PBF_SUM_SPEED2_SUM] = speed2_sum;
    row[PBF_SUM_SPEED2_MAX] = speed2_max;
    row[PBF_SUM_X_SUM] = sx;
    row[PBF_SUM_Y_SUM] = sy;
    row[PBF_SUM_Z_SUM] = sz;
    row[PBF_SUM_OUTSIDE] = outside;
    row[PBF_SUM_NONFINITE] = nonfinite;
    row[PBF_SUM_AT_SPEED_LIMIT] = at_speed_limit;
}
