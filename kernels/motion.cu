// motion.cu: moving obstacles' poses for the coming step (pbfcli/motion.py computes them on the
// host, a row of motion records per step of the interval). Compiled only into variants with
// PBF_MOTION: a scene without motion has no such kernel.
#include "common.cuh"
#if PBF_MOTION

// pbf_move_boundaries: obstacles_out[first + j] = table[row * width + j] for j < width: the
// motion records (struct PbfMotion of each moving obstacle, abi.MOTION_FIELDS) of step `row` of
// the interval, copied as reals. The row is a launch argument, so a captured interval replays
// each step's own row; the host uploads the interval's table before the replay.
// table: [rows * width] real; obstacles_out: the obstacle buffer (its motion records start at
// `first`).
PBF_KERNEL(pbf_move_boundaries) {
    const int j = thread_index();
    if (j >= width) return;
    obstacles_out[first + j] = table[(long long)row * width + j];
}
#endif
