// inflow.cu: emitters and sinks on the device. pbfcli/inflow.py holds the rule (what a sink
// removes, when a layer is due, held or emitted); these kernels carry it out where the state
// lives, so that the state goes to the host only for frames. Compiled only into variants with
// PBF_INFLOW (a scene with an [[emitter]] or a [[sink]]): a scene without them has none of it.
//
// A sink's removal is a stream compaction in original order: pbf_sink_keep flags each particle
// by its original id, the cell table's scan (grid.cu, pbf_scan_*) turns the flags into ranks,
// and pbf_compact moves each survivor to the slot of its rank, which becomes its id. The state
// comes out in original order, the survivors in their order (the host's x[keep]), with no
// float arithmetic and no atomics: deterministic. The host uploads emitted layers after them.
// pbf_inlet_near hands the host the few particles within reach of an inlet's next layer, from
// which it judges whether the inlet is blocked.
#include "common.cuh"
#if PBF_INFLOW

// pbf_sink_keep: keep_out[id[s]] = 0 where x[s] lies inside one of the sink boxes (bounds
// included, each coordinate compared in double with the box's double bounds, as NumPy compares
// the working precision with float64), else 1.  x: [n] real4 (storage order); id: [n] int;
// sinks: [n_sinks * 6] double, (min x, y, z, max x, y, z) per box in solver coordinates;
// keep_out: [n] int indexed by original id.
PBF_KERNEL(pbf_sink_keep) {
    const int s = thread_index();
    if (s >= n) return;
    const real4 p = x[s];
    const double px = p.x, py = p.y, pz = p.z;
    int keep = 1;
    for (int b = 0; b < n_sinks; ++b) {
        const double* box = sinks + 6 * b;
        if (px >= box[0] && py >= box[1] && pz >= box[2] && px <= box[3] && py <= box[4]
            && pz <= box[5])
            keep = 0;
    }
    keep_out[id[s]] = keep;
}

// pbf_compact: the survivors in original order. rank: [n + 1] int, the exclusive scan of the
// keep flags (rank[n] = survivors). The particle in slot s, of original id i = id[s], survives
// where rank[i + 1] > rank[i] and moves to slot r = rank[i] with id r:
//   x_out[r] = x[s]; v_out[r] = v[s]; id_out[r] = r
// x, v, x_out, v_out: [n] real4; id, id_out: [n] int (rows past rank[n] left as they are).
PBF_KERNEL(pbf_compact) {
    const int s = thread_index();
    if (s >= n) return;
    const int i = id[s];
    const int r = rank[i];
    if (rank[i + 1] == r) return;  // removed
    x_out[r] = x[s];
    v_out[r] = v[s];
    id_out[r] = r;
}

// pbf_inlet_near: every particle within reach of a place, its rows copied for the host. A
// particle with |x[s] - place|^2 <= reach^2 (in double) takes slot k = atomicAdd(found, 1) and,
// where k < room, x_out[k] = x[s], v_out[k] = v[s]: the slots' order depends on the atomics,
// the set does not (the host's rule is an "any" over it). found counts every such particle,
// those past room too: the host then launches again with room for all.
// place: [4] double (x, y, z, reach^2), solver coordinates; found: [1] int, zero before the
// launch; x_out, v_out: [room] real4.
PBF_KERNEL(pbf_inlet_near) {
    const int s = thread_index();
    if (s >= n) return;
    const real4 p = x[s];
    const double dx = (double)p.x - place[0], dy = (double)p.y - place[1],
                 dz = (double)p.z - place[2];
    if (dx * dx + dy * dy + dz * dz > place[3]) return;
    const int k = atomicAdd(found, 1);
    if (k < room) {
        x_out[k] = p;
        v_out[k] = v[s];
    }
}
#endif
