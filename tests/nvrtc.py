"""NVRTC through ctypes, for compiling the kernels on a machine without a GPU (CI).

NVRTC compiles to PTX without a device, so the exact compiler and options that
``cupy.RawModule`` uses on the GPU can be checked here. The library comes from the
``nvidia-cuda-nvrtc`` wheel (the test extra) or a CUDA toolkit on the loader's path.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import site
import sys
from pathlib import Path


def find_library() -> str | None:
    """Path (or loader name) of libnvrtc, or None."""
    roots = [Path(p) for p in [*sys.path, *site.getsitepackages()] if p]
    for root in roots:  # the wheel: site-packages/nvidia/cu13/lib/libnvrtc.so.13
        for candidate in sorted(root.glob("nvidia/*/lib/libnvrtc.so*")):
            if "builtins" not in candidate.name:
                return str(candidate)
    return ctypes.util.find_library("nvrtc")


class Nvrtc:
    """The handful of NVRTC calls a compile check needs."""

    def __init__(self, path: str):
        self._lib = ctypes.CDLL(path)

    def version(self) -> tuple[int, int]:
        major, minor = ctypes.c_int(), ctypes.c_int()
        self._lib.nvrtcVersion(ctypes.byref(major), ctypes.byref(minor))
        return major.value, minor.value

    def compile(self, source: str, options: tuple[str, ...],
                name: str = "pbf.cu") -> tuple[int, str, int]:
        """(NVRTC result code, compile log, PTX size in bytes) of one translation unit."""
        lib = self._lib
        program = ctypes.c_void_p()
        rc = lib.nvrtcCreateProgram(ctypes.byref(program), source.encode(), name.encode(),
                                    0, None, None)
        if rc:
            return rc, "nvrtcCreateProgram failed", 0
        try:
            encoded = [o.encode() for o in options]
            rc = lib.nvrtcCompileProgram(program, len(encoded),
                                         (ctypes.c_char_p * len(encoded))(*encoded))
            size = ctypes.c_size_t()
            lib.nvrtcGetProgramLogSize(program, ctypes.byref(size))
            log = ctypes.create_string_buffer(size.value)
            lib.nvrtcGetProgramLog(program, log)
            ptx_size = ctypes.c_size_t()
            if rc == 0:
                lib.nvrtcGetPTXSize(program, ctypes.byref(ptx_size))
            return rc, log.value.decode(errors="replace").strip(), ptx_size.value
        finally:
            lib.nvrtcDestroyProgram(ctypes.byref(program))
