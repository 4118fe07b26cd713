"""Compare two trajectory files dataset by dataset, bit for bit.

Usage: python scripts/compare_trajectories.py A.h5 B.h5 [--digest]

Every dataset's bytes must be equal, and every attribute except those that name the process,
the host, the moment or the wall time of a run. With --digest, print one SHA-256 per dataset of
A instead (a small record to compare against a file made on another machine). Exit 0 when equal.
"""

from __future__ import annotations

import hashlib
import sys

import h5py
import numpy as np

#: attributes that differ between two runs of the same scene that computed the same numbers
VOLATILE = {"created", "writer_pid", "writer_host", "wall_time", "software_version", "device",
            "scene_source", "message", "resumed"}


def digests(path: str) -> dict[str, str]:
    """{dataset or attribute name: SHA-256 of its bytes} of a trajectory file."""
    out: dict[str, str] = {}

    def visit(name, obj):
        for key, value in obj.attrs.items():
            if key not in VOLATILE:
                out[f"{name}@{key}"] = _sha(np.asarray(value))
        if isinstance(obj, h5py.Dataset):
            out[name] = _sha(obj[()])

    with h5py.File(path, "r", locking=False) as f:
        for key, value in f.attrs.items():
            out[f"/@{key}"] = _sha(np.asarray(value))
        f.visititems(visit)
    return out


def _sha(value) -> str:
    array = np.asarray(value)
    data = array.tobytes() if array.dtype != object else repr(array.tolist()).encode()
    return hashlib.sha256(str(array.dtype).encode() + str(array.shape).encode() + data).hexdigest()


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[1] == "--digest":
        for name, digest in sorted(digests(argv[0]).items()):
            print(digest, name)
        return 0
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = digests(argv[0]), digests(argv[1])
    differing = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    for name in differing:
        print(f"differs: {name}")
    print(f"{len(a)} datasets and attributes compared, {len(differing)} differ")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
