"""Damaged trajectories (byte flips, zeroed blocks, truncations of killed and complete files):
`pbf info`, `pbf run --resume` and the reader end within a time limit, exit 0, 1 or 2, and never
give a wrong frame as good. A small sample of scripts/fuzz_trajectories.py (run it for more)."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

FILES = 40


def test_damaged_trajectories_never_hang_crash_or_pass_as_good(tmp_path):
    script = REPO / "scripts" / "fuzz_trajectories.py"
    proc = subprocess.run([sys.executable, str(script), "--files", str(FILES), "--kills", "3",
                           "--seed", "20261216", "--timeout", "30", "--render-every", str(FILES),
                           "--work", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    summary = proc.stdout.strip().splitlines()
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert any(f"{FILES} damaged files; hangs 0, crashes 0, silently wrong 0" in line
               for line in summary), proc.stdout[-2000:]
