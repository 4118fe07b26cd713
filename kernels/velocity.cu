// velocity.cu: velocity from the solved positions, wall and obstacle response (line 21).
#include "common.cuh"

// pbf_update_velocity: for every particle i
//   v_i = (p_i - x_i) / dt
//   each domain axis a: touching the lower (upper) wall within contact_tol and moving into it:
//       v_a *= -restitution, the two other components *= (1 - friction)
//   each obstacle (scene order), touching and moving into it (v . n <= 0):
//       v = (1 - friction) (v - (v.n) n) - restitution (v.n) n
//   a moving one (PBF_MOTION) relative to its surface velocity v_s = v + omega x (p - t):
//       u = v - v_s, touching and u . n <= 0: v = v_s + (1 - friction) (u - (u.n) n) - restitution (u.n) n
//   then |v| is limited to speed_limit = h / dt (direction kept)
// x, p: [n] real4; v_out: [n] real4; obstacles: [n_obstacles * 8] real.
PBF_KERNEL(pbf_update_velocity) {
    const int i = thread_index();
    if (i >= n) return;
    const PbfConsts& c = *consts;
    const real3 pi = xyz(p[i]);
    const real3 xi = xyz(x[i]);
    real v[3] = {(pi.x - xi.x) / c.dt, (pi.y - xi.y) / c.dt, (pi.z - xi.z) / c.dt};
    const real pos[3] = {pi.x, pi.y, pi.z};
    const real upper[3] = {c.upper_x, c.upper_y, c.upper_z};
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        // both tests read v before this axis changes it (as the NumPy reference does)
        const bool lower_hit = pos[a] <= c.contact_tol && v[a] <= real(0);
        const bool upper_hit = pos[a] >= upper[a] - c.contact_tol && v[a] >= real(0);
#pragma unroll
        for (int hit = 0; hit < 2; ++hit) {
            if (hit == 0 ? lower_hit : upper_hit) {
#pragma unroll
                for (int b = 0; b < 3; ++b) v[b] *= (b == a ? c.keep_normal : c.keep_tangent);
            }
        }
    }
    real3 vel = make3(v[0], v[1], v[2]);
#if PBF_OBSTACLES
    for (int k = 0; k < c.n_obstacles; ++k) {
        real3 normal;
        const real dist = obstacle_distance(obstacles, k, pi, normal);
#if PBF_MOTION
        real3 moving;
        if (surface_velocity(obstacles, k, pi, moving)) {
            const real3 rel = vel - moving;
            const real un = rel.x * normal.x + rel.y * normal.y + rel.z * normal.z;
            if (dist <= c.contact_tol && un <= real(0)) {
                const real3 tangent = rel - un * normal;
                vel = moving + (c.keep_tangent * tangent + (c.keep_normal * un) * normal);
            }
            continue;
        }
#endif
        const real vn = dot(vel, normal);
        if (dist <= c.contact_tol && vn <= real(0)) {
            const real3 tangent = vel - vn * normal;
            vel = c.keep_tangent * tangent + (c.keep_normal * vn) * normal;
        }
    }
#endif
    v_out[i] = pack4(limit_speed(c.speed_limit, vel));
}
