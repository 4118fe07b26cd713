"""Emitters and sinks (pbfcli.inflow): the flow rate asked, every particle in a sink removed,
a full tank and a sink over the whole domain, frames of varying count read by every reader,
--resume bit for bit, the backends held to NumPy."""

from __future__ import annotations

import math

import shutil

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbfcli import Simulation, Trajectory, loads_scene, run_scene
from pbfcli.inflow import Inflow, emitted_capacity, inlets
from pbfcli.params import SimParams
from pbfcli.scene import load_scene
from tests.conftest import CONFIGS, assert_one_line_error, assert_same_datasets, kernel_device_param
from tests.test_fuzz import FAST, flipped_copy, info_or_input_error

#: a tank with a pool, a nozzle shooting up, an overflow sink at the far wall
NOZZLE = """
[simulation]
duration = {duration}
dt = 0.005
precision = "{precision}"
backend = "cpu"

[fluid]
spacing = 0.05

[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.6, 0.1, 0.3]

[[emitter]]
center = [0.2, 0.2, 0.15]
direction = [0.3, 1.0, 0.0]
radius = 0.06
speed = 2.0

[[sink]]
min = [0.5, 0.0, 0.0]
max = [0.6, 0.1, 0.3]

[domain]
max = [0.6, 0.8, 0.3]

[output]
fps = 50
"""


def nozzle(duration=0.2, precision="float64", overrides=()):
    return loads_scene(NOZZLE.format(duration=duration, precision=precision),
                       overrides=overrides)


def quiet(line):  # the runs' warnings (rounded frame rates, held emitters) are not the point
    pass


# --------------------------------------------------------------------------- the flow rate

@pytest.mark.parametrize("shape", ["disc", "rectangle"])
def test_the_measured_flow_rate_is_the_rate_asked(shape):
    """Particles emitted x the lattice volume s^3 per second of the window: within 2 % of the
    rate asked (the emitter itself, stepped as a run steps it with the fluid carried on at its
    speed: a 2 s window in 0.002 s steps)."""
    face = 'radius = 0.07' if shape == "disc" else 'size = [0.2, 0.1]'
    scene = loads_scene(f"""
[simulation]
duration = 3.0
dt = 0.002
[fluid]
spacing = 0.02
[[emitter]]
shape = "{shape}"
center = [0.5, 0.5, 0.5]
direction = [1.0, 1.0, 0.0]
{face}
rate = 0.01
start = 0.5
stop = 2.5
[domain]
max = [1.0, 1.0, 1.0]
""")
    params = SimParams.from_scene(scene)
    inflow = Inflow(params, capacity=10**9)
    x = v = np.zeros((0, 3))
    dt, t = params.dt, 0.0
    for _ in range(round(3.0 / dt)):
        x = x + dt * v  # the emitted fluid moves on at its speed (no forces)
        changed = inflow.apply(x, v, t, t + dt)
        if changed is not None:
            x, v = changed
        t += dt
    measured = len(x) * params.spacing ** 3 / (2.5 - 0.5)
    assert abs(measured / 0.01 - 1) < 0.02
    assert inflow.emitted[0] == len(x)
    # the layers are one spacing apart along the direction: nothing overlaps
    from scipy.spatial import cKDTree
    pairs = cKDTree(x).query_pairs(0.999 * params.spacing)
    assert not pairs


def test_a_run_emits_its_layers_and_says_so_in_explain(cli, tmp_path):
    scene = nozzle(duration=0.2)
    params = SimParams.from_scene(scene)
    inlet = inlets(params)[0]
    assert inlet.per_layer == 5  # the disc of radius 0.06 at spacing 0.05: centre and 4
    out = tmp_path / "nozzle.h5"
    run_scene(scene, out, on_warning=quiet)
    with Trajectory(out) as traj:
        _, emitted, held = traj.resume_inflow()[0]
        steps = int(traj.metrics()["step"][-1])
        # the first layer comes in the first step, then one every spacing / speed (the last
        # one due exactly at the end may wait for the next step: the phase is summed per step)
        layers = inlet.speed * steps * params.dt / params.spacing + 1
        assert emitted / inlet.per_layer in (math.floor(layers), math.floor(layers) - 1)
        assert held == 0
    path = tmp_path / "nozzle.toml"
    path.write_text(NOZZLE.format(duration=0.2, precision="float64"))
    explained = cli("run", str(path), "--explain")
    assert explained.exit_code == 0
    assert "emitter[0]   5 particles a layer, 2 m/s" in explained.output
    assert "capacity" in explained.output and "sinks        1" in explained.output


# --------------------------------------------------------------------------- sinks

def test_a_sink_removes_every_particle_that_enters_it(tmp_path):
    out = tmp_path / "sink.h5"
    summary = run_scene(nozzle(duration=0.3), out, on_warning=quiet)
    with Trajectory(out) as traj:
        counts = traj.counts
        lo, hi = np.array([0.5, 0.0, 0.0]), np.array([0.6, 0.1, 0.3])
        for k in range(traj.n_frames):
            x = traj.positions(k)
            inside = np.all((x >= lo) & (x <= hi), axis=1)
            assert not inside.any(), k  # every frame is taken after a step's removal
            assert len(x) == counts[k]
        emitted = traj.resume_inflow()[0, 1]
    assert counts[0] > counts[-1] - emitted  # the sink took some fluid
    assert summary.n_particles == counts[-1]


def test_a_sink_over_the_whole_domain_ends_empty_and_every_reader_copes(cli, tmp_path,
                                                                        scene_file):
    scene = scene_file({"simulation.steps": 6, "simulation.dt": 0.005,
                        "simulation.iterations": None, "simulation.precision": None,
                        "sink": [{"min": [0.0, 0.0, 0.0], "max": [0.6, 0.6, 0.3]}],
                        "output.fps": 100}, name="drain.toml")
    out = tmp_path / "drain.h5"
    assert cli("run", scene, "-o", out, "-q").exit_code == 0
    with Trajectory(out) as traj:
        # the fluid inside the sink is gone before the first frame
        assert traj.n_frames == 4 and (traj.counts == 0).all()
        assert traj.positions(-1).shape == (0, 3)
        assert traj.field("density", -1).shape == (0,)
        assert traj.verify().damage is None
        assert traj.frame(-1).n_points == 0
    info = cli("info", out)
    assert info.exit_code == 0 and "0 first / 0 last" in info.output
    try:
        import vtk
    except ImportError:
        vtk = None
    if vtk is not None:  # VTK's reader returns the empty steps as empty
        reader = vtk.vtkHDFReader()
        reader.SetFileName(str(out))
        reader.UpdateInformation()
        for t in (0.0, 0.01, 0.03):
            reader.UpdateTimeStep(t)
            assert reader.GetOutput().GetNumberOfPoints() == 0
    for fmt in ("ply", "vtp", "vtu"):
        exported = cli("export", out, "-o", tmp_path / fmt, "--format", fmt, "-q")
        assert exported.exit_code == 0, exported.output
        assert len(list((tmp_path / fmt).iterdir())) == 4


# --------------------------------------------------------------------------- a full tank

def test_an_emitter_into_a_full_tank_waits_stably_and_says_so(tmp_path):
    """The inlet inside a tank full of water: blocked, one warning, the run stable."""
    scene = loads_scene("""
[simulation]
steps = 40
dt = 0.005
backend = "cpu"
[fluid]
spacing = 0.05
[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.4, 0.4, 0.2]
[[emitter]]
center = [0.2, 0.2, 0.1]
direction = [0.0, -1.0, 0.0]
radius = 0.05
speed = 1.0
[domain]
max = [0.4, 0.4, 0.2]
[output]
fps = 40
""")
    lines = []
    run_scene(scene, tmp_path / "full.h5", on_warning=lines.append)
    blocked = [line for line in lines if "blocks the inlet" in line]
    assert len(blocked) == 1 and blocked[0].startswith("emitter[0]:")
    with Trajectory(tmp_path / "full.h5") as traj:
        m = traj.metrics()
        assert np.isfinite(m["kinetic_energy"]).all() and (m["outside_domain"] == 0).all()
        assert m["max_density_error"].max() < 0.05
        assert traj.resume_inflow()[0, 2] > 0  # held steps


def test_reaching_the_capacity_stops_the_emission_with_one_warning(tmp_path):
    scene = nozzle(duration=0.3, overrides=["simulation.capacity=150"])
    lines = []
    run_scene(scene, tmp_path / "cap.h5", on_warning=lines.append)
    full = [line for line in lines if "capacity" in line]
    assert len(full) == 1 and "simulation.capacity" in full[0]
    with Trajectory(tmp_path / "cap.h5") as traj:
        assert traj.capacity == 150 and traj.counts.max() <= 150
        assert np.isfinite(traj.metrics()["kinetic_energy"]).all()


def test_the_capacity_is_derived_from_the_emitters_flow():
    scene = nozzle(duration=0.2)
    params = SimParams.from_scene(scene)
    inlet = inlets(params)[0]
    layers = math.floor(inlet.speed * params.n_frames * params.frame_dt / params.spacing) + 2
    assert emitted_capacity(params, 72) == 72 + layers * inlet.per_layer


# --------------------------------------------------------------------------- file and resume

def test_a_scene_without_emitters_writes_todays_layout(tmp_path):
    text = NOZZLE.format(duration=0.05, precision="float64")
    scene = loads_scene(text[:text.index("[[emitter]]")] + text[text.index("[domain]"):])
    sim = Simulation(scene)
    assert sim.inflow is None and not sim.params.varying_count
    out = tmp_path / "plain.h5"
    run_scene(scene, out, on_warning=quiet)
    with h5py.File(out) as f:
        assert "capacity" not in f["pbf"].attrs
        assert f["VTKHDF/NumberOfPoints"].shape == (1,)
        assert (f["VTKHDF/Steps/PartOffsets"][()] == 0).all()
        assert f["VTKHDF/Vertices/NumberOfCells"].shape == (1,)
        assert "inflow_0" not in f["pbf/resume"]


@pytest.mark.parametrize("backend, fields", [("cpu", None), ("numpy", None),
                                             ("cpu", '["position", "density"]')])
def test_a_stopped_run_with_emitters_resumed_gives_the_uninterrupted_file(backend, fields,
                                                                          tmp_path):
    """Also without the velocity field, where the resume slots hold the velocities (the
    capacity's rows, the frame's count of them used)."""
    from tests.test_numba_parity import _StopAfter

    scene = nozzle(duration=0.2, precision="float32",
                   overrides=[f"output.fields={fields}"] if fields else [])
    whole, part = tmp_path / "whole.h5", tmp_path / "part.h5"
    run_scene(scene, whole, backend=backend, on_warning=quiet)
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, part, backend=backend, stop=_StopAfter(5), on_warning=quiet)
    run_scene(scene, part, backend=backend, resume=True, on_warning=quiet)
    assert_same_datasets(whole, part)
    with Trajectory(whole) as traj:
        assert len(set(traj.counts.tolist())) > 2  # the count did vary


def test_frames_of_varying_count_read_back_in_vtk(tmp_path):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    out = tmp_path / "nozzle.h5"
    run_scene(nozzle(duration=0.2), out, on_warning=quiet)
    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(out))
    reader.UpdateInformation()
    with Trajectory(out) as traj:
        assert len(set(traj.counts.tolist())) > 2
        for k in range(traj.n_frames):
            reader.UpdateTimeStep(float(traj.times[k]))
            data = reader.GetOutput()
            assert data.GetNumberOfPoints() == traj.count(k) == data.GetNumberOfVerts()
            np.testing.assert_array_equal(vtk_to_numpy(data.GetPoints().GetData()),
                                          traj.positions(k))
            np.testing.assert_array_equal(
                vtk_to_numpy(data.GetPointData().GetArray("density")), traj.field("density", k))


def test_a_flipped_bit_in_a_frame_of_varying_count_is_named(tmp_path):
    out = tmp_path / "nozzle.h5"
    run_scene(nozzle(duration=0.1), out, on_warning=quiet)
    with h5py.File(out, "r") as f:
        k = 3
        start = int(f["VTKHDF/Steps/PointOffsets"][k])
        info = f["VTKHDF/Points"].id.get_chunk_info_by_coord((start, 0))
    with open(out, "r+b") as raw:
        raw.seek(info.byte_offset + 17)
        byte = raw.read(1)
        raw.seek(info.byte_offset + 17)
        raw.write(bytes([byte[0] ^ 0x10]))
    with Trajectory(out) as traj:
        check = traj.verify()
    assert check.verified == 3 and "Points" in check.damage


# --------------------------------------------------------------------------- parity

def test_numba_follows_numpy_with_emission_and_removal():
    scene = nozzle(duration=0.2)
    sims = [Simulation(scene, backend=name) for name in ("numpy", "cpu")]
    for _ in range(8):
        for sim in sims:
            sim.advance_frame()
        assert sims[0].n_particles == sims[1].n_particles
    (xa, va), (xb, vb) = (sim.state() for sim in sims)
    assert np.linalg.norm(xa - xb) / np.linalg.norm(xa) < 1e-10
    assert np.linalg.norm(va - vb) / np.linalg.norm(va) < 1e-8
    np.testing.assert_array_equal(sims[0].inflow.state(), sims[1].inflow.state())


@pytest.mark.parametrize("kernel_backend", [kernel_device_param(d) for d in ("host", "cupy")],
                         indirect=True)
def test_the_gpu_backend_follows_numpy_with_emission_and_removal(kernel_backend):
    """The GPU backend allocates for the capacity once and runs on views of the live rows."""
    scene = nozzle(duration=0.2)
    gpu, ref = Simulation(scene, backend=kernel_backend), Simulation(scene, backend="numpy")
    allocated = {id(full) for full, _ in gpu.backend._full.values()}
    for _ in range(8):
        gpu.advance_frame()
        ref.advance_frame()
        assert gpu.n_particles == ref.n_particles == gpu.backend.n
    assert gpu.backend.capacity == gpu.capacity
    # the count changed; the arrays are the ones allocated for the capacity at the start
    assert {id(full) for full, _ in gpu.backend._full.values()} == allocated
    assert gpu.inflow.emitted[0] > 0 and gpu.inflow.removed > 0
    (xg, vg), (xr, vr) = gpu.state(), ref.state()
    assert np.linalg.norm(xg - xr) / np.linalg.norm(xr) < 1e-10
    assert np.linalg.norm(vg - vr) / np.linalg.norm(vr) < 1e-8
    assert len(gpu.backend.frame_density()) == gpu.n_particles


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("override, needles", [
    ("emitter.0.radius=0.01", ["emitter[0].radius", "half the fluid spacing"]),
    ("emitter.0.rate=0.01", ["emitter[0].speed", "exactly one of speed"]),
    ("emitter.0.direction=[0, 0, 0]", ["emitter[0].direction", "non-zero"]),
    ("emitter.0.stop=0.0", ["emitter[0].stop", "> 0"]),
    ("emitter.0.start=0.5", ["emitter[0].stop", "after emitter[0].start"]),
    ("emitter.0.center=[0.59, 0.5, 0.15]", ["emitter[0].center", "inside the domain"]),
    ("emitter.0.shape=square", ["emitter[0].shape", "'disc', 'rectangle'"]),
    ("emitter.0.size=[0.1, 0.1]", ["emitter[0].size", "not a key of a disc emitter"]),
    ("emitter.0.speed=-1", ["emitter[0].speed", "> 0"]),
    ("emitter.0.speeed=1", ["emitter[0].speeed", "did you mean"]),
    ("sink.0.max=[0.4, 0.1, 0.3]", ["sink[0].max", "must exceed sink[0].min"]),
    ("simulation.capacity=100", ["simulation.capacity", "100", "initial fluid"]),
    ("simulation.capacity=0", ["simulation.capacity", ">= 1"]),
    ("simulation.solver.warm_start=true", ["simulation.solver.warm_start", "[[emitter]]"]),
])
def test_bad_emitters_and_sinks_are_refused(cli, tmp_path, override, needles):
    scene = tmp_path / "nozzle.toml"
    scene.write_text(NOZZLE.format(duration=0.1, precision="float64"))
    if override == "emitter.0.start=0.5":
        override_args = ["--set", override, "--set", "emitter.0.stop=0.2"]
    else:
        override_args = ["--set", override]
    result = cli("run", scene, "-o", tmp_path / "out.h5", "-q", *override_args)
    assert_one_line_error(result, *needles, code=2)
    assert not (tmp_path / "out.h5").exists()


def test_the_fountain_config_validates_and_its_nozzle_is_above_the_pool():
    scene = load_scene(CONFIGS / "fountain.toml")
    params = SimParams.from_scene(scene)
    (inlet,) = inlets(params)
    assert abs(inlet.speed * inlet.per_layer * params.spacing ** 2 - 0.02) < 1e-12
    assert params.sinks and 2.0 < inlet.speed < 3.0


# --------------------------------------------------------------------------- damaged files

@pytest.fixture(scope="module")
def varying(tmp_path_factory):
    out = tmp_path_factory.mktemp("varying") / "varying.h5"
    run_scene(nozzle(duration=0.1), out, on_warning=quiet)
    return out


@settings(FAST, max_examples=25)
@given(st.lists(st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=16)),
                min_size=1, max_size=6))
def test_corrupted_files_of_varying_count_are_one_line(varying, tmp_path, flips):
    bad = flipped_copy(varying, tmp_path, flips)
    info_or_input_error(bad)
    _resume_inflow_or_input_error(bad)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_missing_or_replaced_objects_of_varying_count_are_one_line(varying, tmp_path, data):
    names = []
    with h5py.File(varying, "r") as f:
        f.visit(names.append)
    bad = tmp_path / "missing.h5"
    shutil.copy(varying, bad)
    with h5py.File(bad, "r+") as f:
        if data.draw(st.booleans()):
            name = data.draw(st.sampled_from(names))
            if name in f:
                del f[name]
            if data.draw(st.booleans()):
                f[name] = data.draw(st.sampled_from([np.arange(3), np.float64(1.5),
                                                     np.array([-7, 10**12])]))
        else:
            del f["pbf"].attrs["capacity"]
            if data.draw(st.booleans()):
                f["pbf"].attrs["capacity"] = data.draw(st.sampled_from(
                    ["junk", -5, [1, 2], 1e300, 3]))
    info_or_input_error(bad)
    _resume_inflow_or_input_error(bad)


def _resume_inflow_or_input_error(path):
    from pbfcli.errors import InputError
    try:
        with Trajectory(path) as traj:
            if traj.n_frames:
                traj.resume_inflow()
                traj.counts  # noqa: B018
    except InputError as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)


def test_inflow_adds_only_the_compaction_kernels_and_no_stage():
    """A scene with emitters or sinks differs from the same scene without them by the inflow
    switch alone: the compaction's kernels (kernels/inflow.cu), which a scene without them
    neither compiles nor launches; the stages and the pass-through are the same."""
    import dataclasses

    from pbfcli.backends.kernels import KernelVariant

    text = NOZZLE.format(duration=0.05, precision="float32")
    plain = loads_scene(text[:text.index("[[emitter]]")] + text[text.index("[domain]"):])
    with_inflow = nozzle(duration=0.05, precision="float32")
    a, b = SimParams.from_scene(plain), SimParams.from_scene(with_inflow)
    va, vb = KernelVariant.for_params(a, False), KernelVariant.for_params(b, False)
    assert not va.inflow and vb == dataclasses.replace(va, inflow=True)
    compaction = {"pbf_sink_keep", "pbf_compact", "pbf_inlet_near"}
    assert not compaction & set(va.kernel_names())
    assert set(vb.kernel_names()) == set(va.kernel_names()) | compaction
    assert a.stages() == b.stages()
    assert not a.varying_count and a.emitters == () and a.sinks == () and a.capacity is None


def test_a_capacity_beyond_the_host_memory_is_refused_in_one_line(cli, tmp_path):
    scene = tmp_path / "nozzle.toml"
    scene.write_text(NOZZLE.format(duration=0.1, precision="float64"))
    result = cli("run", scene, "-o", tmp_path / "out.h5", "-q",
                 "--set", "simulation.capacity=2000000000")
    assert_one_line_error(result, "simulation.capacity", "GiB of host memory", code=2)


def test_a_run_delivers_the_rate_asked_within_two_percent(tmp_path):
    """A nozzle pouring into an empty tank for 1 s, the solver running (Numba): the particles
    it added x s^3 over the window, against the rate asked."""
    scene = loads_scene("""
[simulation]
duration = 1.2
dt = 0.005
backend = "cpu"
[fluid]
spacing = 0.03
[[emitter]]
center = [0.3, 0.5, 0.15]
direction = [0.0, -1.0, 0.0]
radius = 0.045
rate = 0.0162
stop = 1.0
[domain]
max = [0.6, 0.6, 0.3]
[output]
fps = 20
""")
    out = tmp_path / "pour.h5"
    run_scene(scene, out, on_warning=quiet)
    with Trajectory(out) as traj:
        _, emitted, held = traj.resume_inflow()[0]
        assert held == 0 and traj.counts[0] == 0 and traj.counts[-1] == emitted
        assert (traj.metrics()["outside_domain"] == 0).all()
    measured = emitted * 0.03 ** 3 / 1.0
    assert abs(measured / 0.0162 - 1) < 0.02


@pytest.mark.parametrize("override, needles", [
    ("emitter.0.radius=1e300", ["emitter[0].radius", "particles a layer", "at most"]),
    ("emitter.0.speed=1e300", ["emitter[0].speed", "over the run", "at most"]),
])
def test_emitters_beyond_what_a_run_holds_are_refused(cli, tmp_path, override, needles):
    scene = tmp_path / "nozzle.toml"
    scene.write_text(NOZZLE.format(duration=0.1, precision="float64"))
    assert_one_line_error(cli("validate", scene, "--set", override), *needles, code=2)


@pytest.mark.skipif(__import__("os").environ.get("PBF_SKIP_RENDER") == "1",
                    reason="PBF_SKIP_RENDER=1: no offscreen rendering here")
def test_render_draws_frames_of_varying_count_and_empty_ones(cli, tmp_path):
    pytest.importorskip("pyvista")
    out = tmp_path / "nozzle.h5"
    run_scene(nozzle(duration=0.1), out, on_warning=quiet)
    frames = tmp_path / "frames"
    result = cli("render", out, "-o", f"{frames}/", "--size", "160x120", "-q")
    assert result.exit_code == 0, result.output
    with Trajectory(out) as traj:
        assert len(list(frames.iterdir())) == traj.n_frames
        assert len(set(traj.counts.tolist())) > 1
    drain = tmp_path / "drain.toml"
    drain.write_text(NOZZLE.format(duration=0.04, precision="float64").replace(
        "min = [0.5, 0.0, 0.0]\nmax = [0.6, 0.1, 0.3]", "min = [0.0, 0.0, 0.0]\nmax = [0.6, 0.8, 0.3]"))
    empty = tmp_path / "drain.h5"
    assert cli("run", drain, "-o", empty, "-q").exit_code == 0
    with Trajectory(empty) as traj:
        assert traj.counts[0] == 0  # the sink takes everything, the nozzle's layers too
    result = cli("render", empty, "-o", tmp_path / "empty.gif", "--size", "160x120", "-q")
    assert result.exit_code == 0, result.output


def test_killed_runs_with_emitters_resume_to_the_uninterrupted_file(tmp_path):
    """SIGKILL a real `pbf run` of a scene with an emitter and a sink at three random frames
    (each frame's points on chunks of their own: the kill never spoils the frame before)."""
    import random

    from tests.conftest import pbf_process
    from tests.test_resume import kill_at

    scene = tmp_path / "nozzle.toml"
    scene.write_text(NOZZLE.format(duration=0.6, precision="float32"))
    reference = tmp_path / "reference.h5"
    proc = pbf_process("run", scene, "-o", reference, "-q")
    assert proc.communicate(timeout=120)[0] is not None and proc.returncode == 0
    with Trajectory(reference) as traj:
        frames = traj.n_frames
    rng = random.Random(20261218)
    for i in range(3):
        out = tmp_path / f"killed{i}.h5"
        left = kill_at(scene, out, rng.randrange(1, frames - 5), rng.uniform(0, 0.02))
        if 0 < left < frames:
            with Trajectory(out) as traj:  # every complete frame reads back
                assert traj.verify().damage is None
                for k in range(traj.n_frames):
                    assert traj.positions(k).shape == (traj.count(k), 3)
        proc = pbf_process("run", "--resume", scene, "-o", out, "-q")
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        assert_same_datasets(reference, out)
