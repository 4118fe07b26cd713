"""Live reading: while `pbf run` writes a trajectory, readers (pbf's Trajectory, plain h5py in
SWMR mode, `pbf info`) open it and see a growing number of complete, readable frames."""

from __future__ import annotations

import time

import h5py
import numpy as np

from pbfcli import Trajectory
from pbfcli.info import trajectory_info
from tests.conftest import pbf_process, small_scene_text


def test_readers_see_a_growing_number_of_readable_frames(tmp_path):
    scene = tmp_path / "block.toml"
    # long enough for a few reads (each a second or so), however fast the frames are written
    scene.write_text(small_scene_text(steps=1200))
    out = tmp_path / "live.h5"
    proc = pbf_process("run", scene, "-o", out, "-q")
    counts, held_counts, h5py_counts, states = [], [], [], set()
    held = None
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if not out.exists():
                time.sleep(0.01)
                continue
            try:
                traj = Trajectory(out)  # a fresh open each time
            except Exception as exc:  # only while the writer creates the layout
                assert "pbf trajectory" in str(exc) or "HDF5" in str(exc), exc
                time.sleep(0.01)
                continue
            with traj:
                n = traj.n_frames
                counts.append(n)
                if n:
                    last = traj.positions(n - 1)
                    assert last.shape == (traj.n_particles, 3) and np.isfinite(last).all()
                    assert len(traj.times) == n and len(traj.metrics()["step"]) == n
            if held is None:
                held = Trajectory(out)  # one reader kept open, refreshed
            held_counts.append(held.refresh())
            if held_counts[-1]:
                assert np.isfinite(held.positions(held_counts[-1] - 1)).all()
            with h5py.File(out, "r", swmr=True) as f:  # plain h5py, as the README shows
                # (refresh: this process also holds the file open, and HDF5 shares its cache)
                # read the count first, the data after: it can only have grown since
                f["pbf/frames_complete"].refresh()
                h5py_counts.append(int(f["pbf/frames_complete"][()]))
                f["VTKHDF/Points"].refresh()
                k = h5py_counts[-1] - 1
                n_p = int(f["pbf"].attrs["n_particles"])
                if k >= 0:
                    assert f["VTKHDF/Points"].shape[0] >= (k + 1) * n_p
            states.add(trajectory_info(out)["state"])
            time.sleep(0.02)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        if held is not None:
            held.refresh()
            final_held = held.n_frames
            held.close()
    assert proc.returncode == 0, err
    for seq in (counts, held_counts, h5py_counts):
        assert seq == sorted(seq), seq  # never shrinks
    assert len(set(counts)) >= 3 and len(set(held_counts)) >= 3, (counts, held_counts)
    assert "running" in states
    with Trajectory(out) as traj:
        assert traj.n_frames == 601 and traj.status == "complete"
        assert final_held == 601
