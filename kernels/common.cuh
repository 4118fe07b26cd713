// common.cuh: shared __device__ helpers of every pbf stage (vector arithmetic, SPH kernels, lane
// groups, the sorted uniform grid and its neighbour loop, wall terms, collision response).
//
// The loader (pbfcli/backends/kernels.py) puts two things ahead of this header: the variant's
// switches (below), then the declarations generated from pbfcli/backends/abi.py, the one
// description of the kernels' contract that the host reads too: the precision types real and
// real4, struct PbfConsts, the obstacle and motion records (struct PbfObstacle, struct PbfMotion),
// the scan's tile sizes, and PBF_KERNEL(name), each
// kernel's signature (its parameters' names, types and order). The switches:
//   PBF_DOUBLE      1: real = double, 0: real = float
//   PBF_TENSILE     1: s_corr (E5) is compiled into pbf_delta
//   PBF_VORTICITY   1: pbf_vorticity_* kernels exist (E7)
//   PBF_VISCOSITY   1: pbf_viscosity exists (E8)
//   PBF_OBSTACLES   1: obstacles are compiled into pbf_delta and pbf_update_velocity
//   PBF_MOTION      1: obstacles may move: a record's motion names its PbfMotion record (pose
//                   and velocity, rewritten every step by pbf_move_boundaries), and the surface
//                   velocity enters the response of pbf_update_velocity
//   PBF_MESH        1: mesh obstacles: a trilinear signed distance field in the obstacle buffer
//   PBF_HASHED_GRID 1: cell keys are a hash of the cell coordinates (domain large relative to h)
//   PBF_BLOCK       threads per block of every kernel
//   PBF_LANES       threads that share one particle in the neighbour loops (1, 2, 4, ..., 32)
#ifndef PBF_COMMON_CUH
#define PBF_COMMON_CUH

#ifndef PBF_ABI
#error "compile through pbfcli/backends/kernels.py (variant_source): it prepends the switches and the declarations generated from pbfcli/backends/abi.py"
#endif
#if PBF_LANES < 1 || PBF_LANES > 32 || (PBF_LANES & (PBF_LANES - 1)) != 0
#error "PBF_LANES must be a power of two from 1 to 32"
#endif

struct real3 {
    real x, y, z;
};

__device__ __forceinline__ real3 make3(real x, real y, real z) { real3 r = {x, y, z}; return r; }
__device__ __forceinline__ real3 xyz(const real4 a) { return make3(a.x, a.y, a.z); }
__device__ __forceinline__ real3 load3(const real* __restrict__ a) { return make3(a[0], a[1], a[2]); }
__device__ __forceinline__ real4 pack4(const real3 a) {
    real4 r; r.x = a.x; r.y = a.y; r.z = a.z; r.w = real(0); return r;
}
__device__ __forceinline__ real3 operator+(real3 a, real3 b) { return make3(a.x + b.x, a.y + b.y, a.z + b.z); }
__device__ __forceinline__ real3 operator-(real3 a, real3 b) { return make3(a.x - b.x, a.y - b.y, a.z - b.z); }
__device__ __forceinline__ real3 operator*(real s, real3 a) { return make3(s * a.x, s * a.y, s * a.z); }
__device__ __forceinline__ void operator+=(real3& a, real3 b) { a.x += b.x; a.y += b.y; a.z += b.z; }
__device__ __forceinline__ real dot(real3 a, real3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
__device__ __forceinline__ real3 cross(real3 a, real3 b) {
    return make3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}
__device__ __forceinline__ real comp(real3 a, int k) { return k == 0 ? a.x : (k == 1 ? a.y : a.z); }

// Velocities faster than speed_limit are scaled down to it, direction kept (as NumPy's
// _limit_speed and Numba's _limit_speed): beyond one h per step the step's fixed pair set no
// longer describes a particle. The direction is taken from v over its largest component, so that
// finite components whose |v|^2 overflows still keep |v| = limit (not v * limit / inf = 0); an
// infinite component gives NaN, which the run reports. NaN fails the test and passes unchanged.
__device__ __forceinline__ real3 limit_speed(real limit, real3 v) {
    if (!(v.x * v.x + v.y * v.y + v.z * v.z > limit * limit)) return v;
    const real ax = fabs(v.x), ay = fabs(v.y), az = fabs(v.z);
    const real axy = ax > ay ? ax : ay;
    const real largest = axy > az ? axy : az;
    const real3 u = make3(v.x / largest, v.y / largest, v.z / largest);  // |u| in [1, sqrt 3]
    const real scale = limit / sqrt(u.x * u.x + u.y * u.y + u.z * u.z);
    return make3(u.x * scale, u.y * scale, u.z * scale);
}

__device__ __forceinline__ int thread_index() { return blockIdx.x * blockDim.x + threadIdx.x; }

// ---------------------------------------------------------------------------------- lane groups
// The neighbour-loop kernels give each particle a group of PBF_LANES consecutive threads of one
// warp: the lanes split its candidates (for_each_pair) and add their partial sums (group_sum).
// One thread walking ~216 candidates one dependent load after another leaves a small scene
// latency-bound; the loader picks more lanes the fewer particles there are.
__device__ __forceinline__ int particle_index() { return thread_index() / PBF_LANES; }
__device__ __forceinline__ int lane_index() { return PBF_LANES == 1 ? 0 : threadIdx.x % PBF_LANES; }

// The lanes of this thread's group as a shuffle mask (groups never straddle a warp).
__device__ __forceinline__ unsigned int group_mask() {
#if PBF_LANES == 32
    return 0xffffffffu;
#else
    return ((1u << PBF_LANES) - 1u) << ((threadIdx.x & 31u) & ~(unsigned int)(PBF_LANES - 1));
#endif
}

// Sum over the group by a butterfly: every lane ends with the same bits (a + b == b + a), and the
// order of the additions is fixed by the lane numbers, so runs stay bitwise reproducible.
__device__ __forceinline__ real group_sum(real value) {
#if PBF_LANES > 1
    const unsigned int mask = group_mask();
#pragma unroll
    for (int offset = PBF_LANES / 2; offset > 0; offset >>= 1)
        value += __shfl_xor_sync(mask, value, offset, PBF_LANES);
#endif
    return value;
}

__device__ __forceinline__ real3 group_sum(real3 v) {
    return make3(group_sum(v.x), group_sum(v.y), group_sum(v.z));
}

// ---------------------------------------------------------------------------------- SPH kernels
// K1 poly6: W = 315/(64 pi h^9) (h^2 - r^2)^3 for r <= h, else 0 (of r^2, like NumPy's PairKernels).
__device__ __forceinline__ real poly6(const PbfConsts& c, real r2) {
    real q = c.h2 - r2;
    q = q > real(0) ? q : real(0);
    return c.poly6 * q * q * q;
}

// K2 spiky gradient: grad W = -45/(pi h^6) (h - r)^2 r/|r| for 0 < r <= h, exactly 0 otherwise.
__device__ __forceinline__ real3 spiky_grad(const PbfConsts& c, real3 d, real r2) {
    const real r = sqrt(r2);
    if (!(r > real(0) && r <= c.h)) return make3(0, 0, 0);
    const real hr = c.h - r;
    const real s = c.spiky * (hr * hr) / r;
    return s * d;
}

// ---------------------------------------------------------------------------------- pair test
// The pair set of a step: |p0_i - p0_j|^2 <= h^2 at the predicted positions p0, evaluated exactly
// as SciPy's cKDTree does (double, ((dx^2 + dy^2) + dz^2), no fused multiply-add), so that both
// backends agree on pairs at a distance of exactly h (common on a lattice with h = 2 s).
__device__ __forceinline__ bool pair_exact(real4 a, real4 b, double h2) {
    const double dx = __dsub_rn(double(a.x), double(b.x));
    const double dy = __dsub_rn(double(a.y), double(b.y));
    const double dz = __dsub_rn(double(a.z), double(b.z));
    const double s = __dadd_rn(__dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy)), __dmul_rn(dz, dz));
    return s <= h2;
}

__device__ __forceinline__ bool is_pair(const PbfConsts& c, real4 a, real4 b) {
#if PBF_DOUBLE
    return pair_exact(a, b, c.pair_h2);
#else
    // float prefilter: a float difference of two floats is exact to 1 ulp of the result, so
    // outside a band of 1e-5 relative the float answer is the double answer.
    const float dx = a.x - b.x, dy = a.y - b.y, dz = a.z - b.z;
    const float s = dx * dx + dy * dy + dz * dz;
    const float h2 = c.h2;
    if (s < h2 * 0.99999f) return true;
    if (s > h2 * 1.00001f) return false;
    return pair_exact(a, b, c.pair_h2);
#endif
}

// ---------------------------------------------------------------------------------- grid
// Cell of a position: floor(p / cell) per axis in double, clamped to the domain's cells. Clamping
// is 1-Lipschitz, so particles outside the box still find every neighbour in the 27 cells.
__device__ __forceinline__ int cell_axis(real x, double inv_cell, int n) {
    double f = floor(double(x) * inv_cell);
    f = f < 0.0 ? 0.0 : f;
    f = f > double(n - 1) ? double(n - 1) : f;
    return int(f);
}

__device__ __forceinline__ int3 cell_of(const PbfConsts& c, real4 p) {
    return make_int3(cell_axis(p.x, c.inv_cell, c.nx), cell_axis(p.y, c.inv_cell, c.ny),
                     cell_axis(p.z, c.inv_cell, c.nz));
}

// Key of a cell in the cell table: the linear index (x fastest), or a hash of it modulo the
// power-of-two table size when the domain has more cells than the table.
__device__ __forceinline__ int cell_key(const PbfConsts& c, int x, int y, int z) {
#if PBF_HASHED_GRID
    unsigned int hsh = (unsigned int)x * 73856093u ^ (unsigned int)y * 19349663u ^
                       (unsigned int)z * 83492791u;
    return int(hsh & (unsigned int)(c.n_buckets - 1));
#else
    return (z * c.ny + y) * c.nx + x;
#endif
}

// Call f(j) for every j != i with |p0_i - p0_j| <= h (the step's pair set), j in sorted order;
// with PBF_LANES > 1 each lane of i's group takes every PBF_LANES-th candidate of each range.
// start[k] .. start[k+1] is the range of cell key k in the sorted arrays (n_buckets + 1 entries).
// Dense grid: the three cells of a row along x are contiguous, so 9 ranges cover the 27 cells.
// Hashed grid: 27 buckets, each particle checked to really lie in the visited cell, so a bucket
// that two of the 27 cells share is not counted twice.
// LANES: the threads sharing i (PBF_LANES in the lane-group kernels, 1 where one thread walks
// alone, as the neighbour-list build does).
template <int LANES = PBF_LANES, class F>
__device__ __forceinline__ void for_each_pair(const PbfConsts& c, const real4* __restrict__ p0,
                                              const int* __restrict__ start, int i, real4 p0i,
                                              F&& f) {
    const int3 ci = cell_of(c, p0i);
    const int lane = LANES == 1 ? 0 : lane_index();
    for (int z = max(ci.z - 1, 0); z <= min(ci.z + 1, c.nz - 1); ++z) {
        for (int y = max(ci.y - 1, 0); y <= min(ci.y + 1, c.ny - 1); ++y) {
#if PBF_HASHED_GRID
            for (int x = max(ci.x - 1, 0); x <= min(ci.x + 1, c.nx - 1); ++x) {
                const int k = cell_key(c, x, y, z);
                const int e = start[k + 1];
                for (int j = start[k] + lane; j < e; j += LANES) {
                    if (j == i) continue;
                    const real4 p0j = p0[j];
                    const int3 cj = cell_of(c, p0j);
                    if (cj.x != x || cj.y != y || cj.z != z) continue;
                    if (is_pair(c, p0i, p0j)) f(j);
                }
            }
#else
            const int row = (z * c.ny + y) * c.nx;
            const int b = start[row + max(ci.x - 1, 0)];
            const int e = start[row + min(ci.x + 1, c.nx - 1) + 1];
            for (int j = b + lane; j < e; j += LANES) {
                if (j == i) continue;
                if (is_pair(c, p0i, p0[j])) f(j);
            }
#endif
        }
    }
}

// ---------------------------------------------------------------------------------- collisions
__device__ __forceinline__ real clamp_real(real x, real lo, real hi) {
    return x < lo ? lo : (x > hi ? hi : x);
}

// The obstacle buffer starts with one struct PbfObstacle per obstacle (generated from abi.py with
// its kind codes): its kind, the kind's shape (sphere: centre, radius; box: centre, half_extent,
// computed on the host as NumPy does; plane: point, unit normal towards the fluid; mesh: its
// grid's origin, spacing and block), and the offset of a moving obstacle's struct PbfMotion.
__device__ __forceinline__ const PbfObstacle* obstacle_record(const real* __restrict__ obstacles,
                                                              int k) {
    return reinterpret_cast<const PbfObstacle*>(obstacles) + k;
}

__device__ __forceinline__ const PbfMotion* motion_record(const real* __restrict__ obstacles,
                                                          int offset) {
    return reinterpret_cast<const PbfMotion*>(obstacles + offset);
}

#if PBF_MESH
// A mesh's signed distance (as pbfcli.mesh.MeshSDF.distance): the record's origin (the grid's
// first point), spacing and grid (the offset of its block: [nx, ny, nz, 0] then the values, z
// fastest).
// u = (p - origin) / dx clamped to the grid; d = trilinear blend of the 8 corners (z, then y,
// then x); normal = the normalised gradient of the blend; outside the grid, the distance to it
// is added and the normal points away from it.
__device__ __forceinline__ real mesh_distance(const real* __restrict__ obstacles,
                                              const PbfObstacle_mesh& mesh, real3 p, real3& normal) {
    const real dx = mesh.spacing;
    const int head = int(mesh.grid);
    const int nx = int(obstacles[head]), ny = int(obstacles[head + 1]), nz = int(obstacles[head + 2]);
    const real* __restrict__ values = obstacles + head + PBF_MESH_HEADER;
    const real inv = real(1) / dx;
    const real ux = (p.x - mesh.origin[0]) * inv;
    const real uy = (p.y - mesh.origin[1]) * inv;
    const real uz = (p.z - mesh.origin[2]) * inv;
    const real cx = clamp_real(ux, real(0), real(nx - 1));
    const real cy = clamp_real(uy, real(0), real(ny - 1));
    const real cz = clamp_real(uz, real(0), real(nz - 1));
    const int ix = min(int(floor(cx)), nx - 2), iy = min(int(floor(cy)), ny - 2),
              iz = min(int(floor(cz)), nz - 2);
    const real fx = cx - real(ix), fy = cy - real(iy), fz = cz - real(iz);
    const real gx = real(1) - fx, gy = real(1) - fy, gz = real(1) - fz;
    const int i00 = (ix * ny + iy) * nz + iz, i01 = i00 + nz, i10 = i00 + ny * nz, i11 = i10 + nz;
    const real c000 = values[i00], c001 = values[i00 + 1], c010 = values[i01], c011 = values[i01 + 1];
    const real c100 = values[i10], c101 = values[i10 + 1], c110 = values[i11], c111 = values[i11 + 1];
    const real z00 = c000 * gz + c001 * fz, z01 = c010 * gz + c011 * fz;
    const real z10 = c100 * gz + c101 * fz, z11 = c110 * gz + c111 * fz;
    const real y0 = z00 * gy + z01 * fy, y1 = z10 * gy + z11 * fy;
    const real dist = y0 * gx + y1 * fx;
    const real ax = y1 - y0;
    const real ay = (z01 - z00) * gx + (z11 - z10) * fx;
    const real az = ((c001 - c000) * gy + (c011 - c010) * fy) * gx
                  + ((c101 - c100) * gy + (c111 - c110) * fy) * fx;
    const real ox = (ux - cx) * dx, oy = (uy - cy) * dx, oz = (uz - cz) * dx;
    const real out = sqrt(ox * ox + oy * oy + oz * oz);
    if (out > real(0)) {
        normal = make3(ox / out, oy / out, oz / out);
    } else {
        const real length = sqrt(ax * ax + ay * ay + az * az);
        normal = length > real(0) ? make3(ax / length, ay / length, az / length) : make3(0, 1, 0);
    }
    return dist + out;
}
#endif

// Signed distance (negative inside) and outward unit normal of the shape of record o at p, in
// the obstacle's own frame (as NumPy's _shape_distance).
__device__ __forceinline__ real shape_distance(const real* __restrict__ obstacles,
                                               const PbfObstacle* __restrict__ o, real3 p,
                                               real3& normal) {
    const int kind = int(o->kind);
#if PBF_MESH
    if (kind == PBF_OBSTACLE_MESH) return mesh_distance(obstacles, o->mesh, p, normal);
#endif
    if (kind == PBF_OBSTACLE_SPHERE) {
        const real3 rel = p - load3(o->sphere.centre);
        const real dist = sqrt(dot(rel, rel));
        normal = dist > real(0) ? make3(rel.x / dist, rel.y / dist, rel.z / dist) : make3(0, 1, 0);
        return dist - o->sphere.radius;
    }
    if (kind == PBF_OBSTACLE_PLANE) {
        const real3 n = load3(o->plane.normal);
        normal = n;
        const real3 rel = p - load3(o->plane.point);
        return rel.x * n.x + rel.y * n.y + rel.z * n.z;
    }
    const real3 rel = p - load3(o->box.centre);
    const real3 half = load3(o->box.half_extent);
    const real3 d = make3(fabs(rel.x) - half.x, fabs(rel.y) - half.y, fabs(rel.z) - half.z);
    int axis = 0;  // the face nearest to (or the most outside) the point; first on ties
    real dmax = d.x;
    if (d.y > dmax) { axis = 1; dmax = d.y; }
    if (d.z > dmax) { axis = 2; dmax = d.z; }
    const real sign = comp(rel, axis) >= real(0) ? real(1) : real(-1);
    normal = make3(axis == 0 ? sign : real(0), axis == 1 ? sign : real(0), axis == 2 ? sign : real(0));
    const real ox = d.x > real(0) ? d.x : real(0);
    const real oy = d.y > real(0) ? d.y : real(0);
    const real oz = d.z > real(0) ? d.z : real(0);
    const real outside = sqrt(ox * ox + oy * oy + oz * oz);
    return outside + (dmax < real(0) ? dmax : real(0));
}

// Signed distance (negative inside) and outward unit normal of obstacle k at p (as NumPy's
// obstacle_distance). A moving obstacle (PBF_MOTION: its record's motion is the offset of its
// PbfMotion, rotation R row-major and translation t) is evaluated in its body frame at
// R^T (p - t), its normal turned back by R.
__device__ __forceinline__ real obstacle_distance(const real* __restrict__ obstacles, int k, real3 p,
                                                  real3& normal) {
    const PbfObstacle* __restrict__ o = obstacle_record(obstacles, k);
#if PBF_MOTION
    const int f = int(o->motion);
    if (f != 0) {
        const PbfMotion* __restrict__ m = motion_record(obstacles, f);
        const real* __restrict__ r = m->rotation;
        const real3 rel = p - load3(m->translation);
        const real3 body = make3(r[0] * rel.x + r[3] * rel.y + r[6] * rel.z,
                                 r[1] * rel.x + r[4] * rel.y + r[7] * rel.z,
                                 r[2] * rel.x + r[5] * rel.y + r[8] * rel.z);
        real3 nb;
        const real dist = shape_distance(obstacles, o, body, nb);
        normal = make3(r[0] * nb.x + r[1] * nb.y + r[2] * nb.z, r[3] * nb.x + r[4] * nb.y + r[5] * nb.z,
                       r[6] * nb.x + r[7] * nb.y + r[8] * nb.z);
        return dist;
    }
#endif
    return shape_distance(obstacles, o, p, normal);
}

#if PBF_MOTION
// Whether obstacle k moves, and its surface velocity v + omega x (p - t) at p (pbfcli.motion).
__device__ __forceinline__ bool surface_velocity(const real* __restrict__ obstacles, int k, real3 p,
                                                 real3& velocity) {
    const int f = int(obstacle_record(obstacles, k)->motion);
    if (f == 0) return false;
    const PbfMotion* __restrict__ m = motion_record(obstacles, f);
    const real3 rel = p - load3(m->translation);
    const real3 v = load3(m->velocity), w = load3(m->omega);
    velocity = make3(v.x + (w.y * rel.z - w.z * rel.y), v.y + (w.z * rel.x - w.x * rel.z),
                     v.z + (w.x * rel.y - w.y * rel.x));
    return true;
}
#endif

// Distance and unit normal (into the fluid) of boundary k: the six domain walls, then obstacles.
__device__ __forceinline__ real boundary_distance(const PbfConsts& c, const real* __restrict__ obstacles,
                                                  int k, real3 p, real3& normal) {
    if (k < 6) {
        const int axis = k / 2;
        const bool upper = k % 2;
        const real s = upper ? real(-1) : real(1);
        normal = make3(axis == 0 ? s : real(0), axis == 1 ? s : real(0), axis == 2 ? s : real(0));
        const real x = comp(p, axis);
        const real top = axis == 0 ? c.upper_x : (axis == 1 ? c.upper_y : c.upper_z);
        return upper ? top - x : x;
    }
    return obstacle_distance(obstacles, k - 6, p, normal);
}

// Fraction F(d) of the kernel support (K1) beyond a plane at distance d
// (pbfcli/boundary_akinci2012.py, wall_density):
// F = (pi c / 4) int_d^h (h^2 - z^2)^4 dz, c = 315 / (64 pi h^9).
__device__ __forceinline__ real wall_fraction(const PbfConsts& c, real d) {
    d = clamp_real(d, real(0), c.h);
    const real h = c.h, h2 = c.h2, h4 = h2 * h2, h6 = h4 * h2, h8 = h4 * h4;
    const real d2 = d * d;
    const real at_d = d * (h8 + d2 * (real(-4) / 3 * h6 + d2 * (real(6) / 5 * h4
                      + d2 * (real(-4) / 7 * h2 + d2 / 9))));
    const real at_h = h * h8 * real(128.0 / 315.0);
    return real(3.14159265358979323846 / 4) * c.poly6 * (at_h - at_d);
}

// |integral of grad W (K2) beyond a plane at distance d|
// (pbfcli/boundary_akinci2012.py, wall_gradient):
// S = (30 / h^6) [h (h - d)^4 / 4 - (h - d)^5 / 5].
__device__ __forceinline__ real wall_strength(const PbfConsts& c, real d) {
    const real reach = clamp_real(c.h - d, real(0), c.h);
    const real r4 = reach * reach * reach * reach;
    const real h6 = c.h2 * c.h2 * c.h2;
    return real(30) / h6 * (c.h * r4 / real(4) - r4 * reach / real(5));
}

// Density and sum_j grad W that fluid continued beyond the domain walls and obstacles adds to
// particle p (E1, E3): boundaries combined as independent, 1 - prod_k (1 - F_k). Same as
// NumpyBackend._wall_terms: six walls in the order -x, +x, -y, +y, -z, +z, then obstacles.
__device__ __forceinline__ void wall_terms(const PbfConsts& c, const real* __restrict__ obstacles,
                                           real3 p, real& rho, real3& grad) {
    const int n_bounds = 6 + (PBF_OBSTACLES ? c.n_obstacles : 0);
    real free_part = real(1);
    for (int k = 0; k < n_bounds; ++k) {
        real3 normal;
        const real d = boundary_distance(c, obstacles, k, p, normal);
        free_part *= real(1) - wall_fraction(c, d);
    }
    rho = c.wall_density * (real(1) - free_part);
    grad = make3(0, 0, 0);
    for (int k = 0; k < n_bounds; ++k) {
        real3 normal;
        const real d = boundary_distance(c, obstacles, k, p, normal);
        if (d >= c.h) continue;
        const real others = free_part / (real(1) - wall_fraction(c, d));
        grad += (-c.wall_number * wall_strength(c, d) * others) * normal;  // towards the wall
    }
}

// Collision response of a position: obstacles in scene order push p out along their normal, then
// the domain box [0, upper] has the last word.
__device__ __forceinline__ real3 collide(const PbfConsts& c, const real* __restrict__ obstacles, real3 p) {
#if PBF_OBSTACLES
    for (int k = 0; k < c.n_obstacles; ++k) {
        real3 normal;
        const real dist = obstacle_distance(obstacles, k, p, normal);
        if (dist < real(0)) p = p - dist * normal;
    }
#endif
    return make3(clamp_real(p.x, real(0), c.upper_x), clamp_real(p.y, real(0), c.upper_y),
                 clamp_real(p.z, real(0), c.upper_z));
}

#endif  // PBF_COMMON_CUH
