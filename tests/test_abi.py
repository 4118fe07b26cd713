"""The kernels' contract (pbfcli/backends/abi.py): the struct layout the host packs is the C
struct's, every kernel is defined through its generated signature, and a launch whose arguments
do not match the declaration is refused before it reaches a device."""

from __future__ import annotations

import re
import shutil
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest

from pbfcli.backends import abi
from pbfcli.backends.kernels import STAGE_SOURCES, KernelVariant, read_source

GXX = shutil.which("g++")


@pytest.mark.skipif(GXX is None, reason="g++ not on PATH")
@pytest.mark.parametrize("double", [False, True], ids=["float32", "float64"])
def test_packed_consts_have_the_c_struct_layout(double, tmp_path):
    """offsetof of every field and sizeof(PbfConsts), from the generated header compiled as C++,
    equal the numpy record's (what pack_consts uploads)."""
    prints = "\n".join(f'    std::printf("{c.name} %zu\\n", offsetof(PbfConsts, {c.name}));'
                       for c in abi.CONSTS)
    source = tmp_path / "layout.cpp"
    source.write_text(f"""#include <cstddef>
#include <cstdio>
#define PBF_DOUBLE {int(double)}
struct alignas(16) float4 {{ float x, y, z, w; }};
struct alignas(16) double4 {{ double x, y, z, w; }};
{abi.cuda_header()}
int main() {{
{prints}
    std::printf("sizeof %zu\\n", sizeof(PbfConsts));
}}
""")
    exe = tmp_path / "layout"
    subprocess.run([GXX, "-std=c++17", str(source), "-o", str(exe)], check=True, timeout=120)
    out = dict(line.split() for line in subprocess.run(
        [str(exe)], capture_output=True, text=True, check=True).stdout.splitlines())
    record = abi.consts_dtype(np.float64 if double else np.float32)
    assert {name: int(out[name]) for name in record.names} == \
        {name: record.fields[name][1] for name in record.names}
    assert int(out["sizeof"]) == record.itemsize


@pytest.mark.skipif(GXX is None, reason="g++ not on PATH")
@pytest.mark.parametrize("double", [False, True], ids=["float32", "float64"])
def test_packed_obstacle_and_motion_records_have_the_c_struct_layout(double, tmp_path):
    """offsetof every field of struct PbfObstacle (each kind's shape) and struct PbfMotion, and
    their sizes, from the generated header compiled as C++, equal the records pack_obstacles
    and motion_rows pack: a box packed from its min and max reads back as centre and
    half_extent, a moving obstacle's motion as the offset of its rotation, translation, ..."""
    real = np.float64 if double else np.float32
    members = [(f"{kind}.{f.name}", abi.record_dtype(abi.obstacle_fields(kind), real), f.name)
               for kind in abi.OBSTACLE_SHAPES for f in abi.obstacle_fields(kind)
               if f.name not in ("kind", "motion")]
    members += [(name, abi.record_dtype(abi.obstacle_fields("box"), real), name)
                for name in ("kind", "motion")]
    prints = [f'    std::printf("PbfObstacle.{member} %zu\\n", offsetof(PbfObstacle, {member}));'
              for member, _, _ in members]
    prints += [f'    std::printf("PbfMotion.{f.name} %zu\\n", offsetof(PbfMotion, {f.name}));'
               for f in abi.MOTION_FIELDS]
    source = tmp_path / "records.cpp"
    source.write_text(f"""#include <cstddef>
#include <cstdio>
#define PBF_DOUBLE {int(double)}
struct alignas(16) float4 {{ float x, y, z, w; }};
struct alignas(16) double4 {{ double x, y, z, w; }};
{abi.cuda_header()}
int main() {{
{chr(10).join(prints)}
    std::printf("sizeof.PbfObstacle %zu\\n", sizeof(PbfObstacle));
    std::printf("sizeof.PbfMotion %zu\\n", sizeof(PbfMotion));
}}
""")
    exe = tmp_path / "records"
    subprocess.run([GXX, "-std=c++17", str(source), "-o", str(exe)], check=True, timeout=120)
    out = dict(line.split() for line in subprocess.run(
        [str(exe)], capture_output=True, text=True, check=True).stdout.splitlines())
    motion = abi.record_dtype(abi.MOTION_FIELDS, real)
    expected = {f"PbfObstacle.{member}": record.fields[name][1]
                for member, record, name in members}
    expected.update({f"PbfMotion.{name}": motion.fields[name][1] for name in motion.names})
    expected.update({"sizeof.PbfObstacle": abi.OBSTACLE_STRIDE * np.dtype(real).itemsize,
                     "sizeof.PbfMotion": abi.MOTION_STRIDE * np.dtype(real).itemsize})
    assert {key: int(value) for key, value in out.items()} == expected


def test_a_box_is_packed_as_its_centre_and_half_extent_and_a_pose_by_its_field_names():
    from pbfcli.motion import Pose

    params = SimpleNamespace(dtype=np.dtype(np.float32), obstacles=[
        SimpleNamespace(kind="box", a=(0.1, 0.2, 0.3), b=(0.5, 0.4, 0.9), motion=None),
        SimpleNamespace(kind="sphere", a=(1.0, 2.0, 3.0), b=(0.25, 0.0, 0.0), motion="moving")])
    rotation = np.arange(9.0).reshape(3, 3) / 10
    pose = Pose(rotation, np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]),
                np.array([7.0, 8.0, 9.0]))
    buffer = abi.pack_obstacles(params, poses=[None, pose])
    box, sphere = (buffer[k * abi.OBSTACLE_STRIDE:(k + 1) * abi.OBSTACLE_STRIDE].view(
        abi.record_dtype(abi.obstacle_fields(kind), np.float32))[0]
        for k, kind in enumerate(("box", "sphere")))
    assert box["kind"] == abi.OBSTACLE_KINDS["box"] and box["motion"] == 0
    low, high = np.array(params.obstacles[0].a), np.array(params.obstacles[0].b)
    assert np.array_equal(box["centre"], np.float32((low + high) / 2))
    assert np.array_equal(box["half_extent"], np.float32((high - low) / 2))
    assert sphere["radius"] == np.float32(0.25) and sphere["motion"] == 2 * abi.OBSTACLE_STRIDE
    record = buffer[int(sphere["motion"]):].view(abi.record_dtype(abi.MOTION_FIELDS,
                                                                   np.float32))[0]
    assert np.array_equal(record["rotation"], np.float32(rotation.reshape(9)))
    assert [list(record[name]) for name in ("translation", "velocity", "omega")] == \
        [[1, 2, 3], [4, 5, 6], [7, 8, 9]]


def test_every_kernel_is_defined_through_its_generated_signature():
    """Each declared kernel has one definition, PBF_KERNEL(name), and no .cu writes a kernel
    signature, the constants' struct or the scan's tile sizes by hand."""
    sources = {name: read_source(name) for name in STAGE_SOURCES}
    text = "\n".join(sources.values()) + read_source("common.cuh")
    defined = re.findall(r"^PBF_KERNEL\((\w+)\)", text, re.MULTILINE)
    assert sorted(defined) == sorted(abi.KERNELS)
    assert "__global__" not in text
    assert "struct PbfConsts" not in text.replace("// real4, struct PbfConsts", "")
    assert "#define PBF_SCAN" not in text and "#define PBF_OBSTACLE" not in text


def _lambda_kernel(common=None) -> abi.BoundKernel:
    variant = KernelVariant(double=True, lanes=4)
    return variant.bind(null=0, common=common)["pbf_lambda"]


def _lambda_args(n=100, real=np.float64):
    return dict(n=n, consts=np.zeros(abi.consts_dtype(real).itemsize, np.uint8),
                obstacles=np.zeros(8, real), p0=np.zeros((n, 4), real),
                p=np.zeros((n, 4), real), start=np.zeros(10, np.int32),
                lambda_out=np.zeros(n, real), rho_out=np.zeros(n, real))


def test_a_launch_orders_named_arguments_and_computes_its_grid():
    args = _lambda_args()
    blocks, threads, values = _lambda_kernel().prepare(args)
    assert threads == 128 and blocks == -(-100 * 4 // 128)  # a lane group per particle
    assert all(v is args[a.name] for a, v in zip(abi.KERNELS["pbf_lambda"].args[1:], values[1:])
               if args[a.name] is not None)
    assert values[0] == 100 and values[0].dtype == np.int32
    assert values[3] is args["p0"] and values[4] is args["p"] and values[7] is args["rho_out"]
    delta_args = {k: v for k, v in _lambda_args().items() if k not in ("lambda_out", "rho_out")}
    delta_args.update(lambdas=np.zeros(100), p_out=np.zeros((100, 4)), delta_out=None,
                      p_prev=None, solver=None, lambda_sum=None)
    delta_values = KernelVariant(double=True).bind(null=0)["pbf_delta"].prepare(delta_args)[2]
    assert delta_values[7] is delta_args["p_out"]
    assert list(delta_values[8:]) == [0] * 4  # the null pointer the kernel was bound with
    common = {k: args.pop(k) for k in ("n", "consts", "obstacles", "start")}
    assert _lambda_kernel(common).prepare(args)[2][3] is args["p0"]  # shared ones bound once
    tiles = KernelVariant().bind()["pbf_scan_tiles"].prepare(
        dict(m=5000, count=np.zeros(5000, np.int32), start=np.zeros(5001, np.int32),
             tile_sums=np.zeros(5, np.int32)))
    assert tiles[:2] == (5, abi.SCAN_THREADS)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("rho_out"), "missing rho_out"),
    (lambda a: a.update(rho=a["rho_out"]), "unknown rho"),
    (lambda a: a.update(p=np.zeros((100, 4), np.float32)), "'p' is float32[100, 4], expected float64[n, 4]"),
    (lambda a: a.update(p0=np.zeros((99, 4))), "'p0' is float64[99, 4]"),
    (lambda a: a.update(p0=np.zeros((100, 3))), "'p0' is float64[100, 3]"),
    (lambda a: a.update(start=np.zeros(10, np.int64)), "'start' is int64"),
    (lambda a: a.update(lambda_out=None), "'lambda_out' may not be None"),
])
def test_a_launch_that_does_not_match_the_declaration_is_refused(change, message):
    args = _lambda_args()
    change(args)
    with pytest.raises(abi.LaunchError, match=re.escape(message)):
        _lambda_kernel().prepare(args)


def test_nullable_outputs_take_the_devices_null():
    variant = KernelVariant()
    n, real = 10, np.float32
    args = dict(_lambda_args(n, real), lambdas=np.zeros(n, real), p_out=None,
                delta_out=np.zeros((n, 4), real), p_prev=None, solver=None, lambda_sum=None)
    del args["lambda_out"], args["rho_out"]
    values = variant.bind(null="NULL")["pbf_delta"].prepare(args)[2]
    names = [a.name for a in abi.KERNELS["pbf_delta"].args]
    assert values[names.index("p_out")] == "NULL"
    assert values[names.index("delta_out")] is args["delta_out"]
