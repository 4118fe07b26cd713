"""SIGKILLs of `pbf run` and `pbf run --resume`, at random moments and in each window of the
file's life, and what they leave.

Usage: python scripts/kill_campaign.py [--random 50] [--per-window 10] [--seed 1] [--work DIR]
       [--json OUT.json]

Random moments: a run is killed after a random delay, then (often) its ``--resume`` too, up to
three times in a chain, and a last ``--resume`` runs to the end. Windows: tests/io_faults.c,
preloaded, kills the process at its n-th write to the trajectory, n chosen inside a window
measured first by a probe run (the same library, counting writes, with marks at the writer's
steps): a run's creation of the file (its layout), its first frame (written to ``.NAME.part``
and moved to its path after it) and its close; a ``--resume``'s repair and reopening of the file
and its close, each of a file left by a run killed at a random write of its middle frames (that
resume probed first).

After each kill: the complete frames the file held before the kill (seen by a reader polling
the file, or, in a window, every frame whose writes all came before the kill) must all still be
there ("lost" counts those missing) and equal to the uninterrupted run's ("changed"). Each
chain ends with a ``--resume`` that must exit 0 ("resume failures" counts those that do not),
and the finished file must equal the uninterrupted run's (scripts/compare_trajectories.py's
comparison: every dataset, every attribute but those naming the process, host and moment).

Every command runs in a session (process group) of its own, killed whole. Prints a table per
window and exits 1 if any frame was lost or changed, any resume failed or any finished file
differs.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_trajectories import digests  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# the fuzz's scene (216 particles, 31 frames, one every 2 steps: a run of about a second)
from fuzz_trajectories import SCENE  # noqa: E402

#: the fault library of tests/io_faults.c with its write counter readable (ctypes)
FAULTS_SOURCE = """#include "{source}"
long pbf_fault_writes(void) {{ return seen; }}
"""

#: run in a probe: `pbf run` in this process, the write counter read at the writer's steps
PROBE = r"""
import ctypes, json, sys
from pbfcli import load_scene, run_scene
from pbfcli.trajectory import writer as w

count = ctypes.CDLL(None).pbf_fault_writes
count.restype = ctypes.c_long
marks = []
W = w.TrajectoryWriter
init, frame, close, reopen = W.__init__, W.write_frame, W.close, W.reopen.__func__

def init_(self, *a, **k):
    init(self, *a, **k)
    if not k.get("_reopen"):
        marks.append(["created", count()])

def frame_(self, *a, **k):
    frame(self, *a, **k)
    marks.append(["frame", self.frames - 1, count()])

def close_(self, *a, **k):
    marks.append(["close", count()])
    close(self, *a, **k)
    marks.append(["closed", count()])

def reopen_(cls, *a, **k):
    marks.append(["reopen", count()])
    out = reopen(cls, *a, **k)
    marks.append(["reopened", count()])
    return out

W.__init__, W.write_frame, W.close, W.reopen = init_, frame_, close_, classmethod(reopen_)
scene, out, resume = sys.argv[1], sys.argv[2], sys.argv[3] == "resume"
run_scene(load_scene(scene), out, resume=resume)
print(json.dumps(marks))
"""


# --------------------------------------------------------------------------- processes
def kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def start(*args, env=None) -> subprocess.Popen:
    """`pbf ARGS` as a process leading a session of its own, output captured."""
    return subprocess.Popen([sys.executable, "-m", "pbfcli.cli", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True, cwd=tempfile.gettempdir())


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    """(exit status, stderr) of a process run to its end (killed, group and all, past
    ``timeout``: then the status is None)."""
    try:
        _, err = proc.communicate(timeout=timeout)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        kill_group(proc.pid)
        _, err = proc.communicate()
        code = None
    kill_group(proc.pid)  # anything it left running
    return code, err


def faulty_env(library: Path, at: int | None = None) -> dict:
    env = dict(os.environ, LD_PRELOAD=str(library))
    if at is not None:
        env.update(PBF_FAULT="kill", PBF_FAULT_AT=str(at))
    return env


# --------------------------------------------------------------------------- judging
class Reference:
    """The uninterrupted run's frames and its file's digests."""

    def __init__(self, path: Path):
        from pbfcli import Trajectory

        self.path = path
        self.digests = digests(str(path))
        with Trajectory(path) as traj:
            self.frames = [self._frame(traj, k) for k in range(traj.n_frames)]

    @staticmethod
    def _frame(traj, k: int) -> list[np.ndarray]:
        return [traj.positions(k), *(traj.field(name, k) for name in traj.fields),
                np.asarray(traj.times[k])]

    def judge(self, path: Path, before: int) -> tuple[int, int, int]:
        """(frames lost, frames changed, frames now) of the file a kill left, which held
        ``before`` complete frames before it (no file: no frame)."""
        from pbfcli import Trajectory
        from pbfcli.errors import InputError

        if not path.exists():
            return before, 0, 0
        try:
            with Trajectory(path) as traj:
                now = traj.n_frames
                changed = 0
                for k in range(min(now, len(self.frames))):
                    try:
                        got = self._frame(traj, k)
                    except InputError:
                        changed += 1
                        continue
                    changed += any(a.shape != b.shape or a.tobytes() != b.tobytes()
                                   for a, b in zip(got, self.frames[k]))
                changed += max(0, now - len(self.frames))
        except InputError:
            return before, 0, 0  # unreadable: every frame it held is lost
        return max(0, before - now), changed, now

    def same_file(self, path: Path) -> bool:
        try:
            return path.exists() and digests(str(path)) == self.digests
        except Exception:  # noqa: BLE001 (a file that does not read is not the same)
            return False


def frames_now(path: Path) -> int:
    """Complete frames a reader sees in ``path`` now (0 while it cannot be opened)."""
    from pbfcli import Trajectory

    try:
        with Trajectory(path) as traj:
            return traj.n_frames
    except Exception:  # noqa: BLE001 (not there yet, being created)
        return 0


@dataclass
class Window:
    """What the kills of one window did."""

    name: str
    kills: int = 0
    #: distinct kill points of the window: (the write its file's run was killed at, for a
    #: resume, else 0; the write this process was killed at)
    fault_points: set = field(default_factory=set)
    frames_lost: int = 0
    frames_changed: int = 0
    resume_failures: int = 0
    finished: int = 0
    finished_equal: int = 0
    ended_before_kill: int = 0  # random moments that came after the process had finished
    resume_kills: int = 0  # kills of a --resume
    kills_with_frames: int = 0  # kills of a process whose file held complete frames
    problems: list = field(default_factory=list)

    def kill_judged(self, ref: Reference, path: Path, before: int, what: str,
                    resume: bool) -> int:
        lost, changed, now = ref.judge(path, before)
        self.kills += 1
        self.resume_kills += resume
        self.kills_with_frames += before > 0
        self.frames_lost += lost
        self.frames_changed += changed
        if lost or changed:
            self.problems.append(f"{what}: {lost} frames lost, {changed} changed "
                                 f"({before} before the kill, {now} after)")
        return now

    def resume_to_end(self, ref: Reference, scene: Path, out: Path, what: str) -> None:
        code, err = finish(start("run", "--resume", scene, "-o", out, "-q"))
        self.finished += 1
        if code != 0:
            self.resume_failures += 1
            self.problems.append(f"{what}: the last --resume exited {code}: {err.strip()[-300:]}")
        elif ref.same_file(out):
            self.finished_equal += 1
        else:
            self.problems.append(f"{what}: the finished file differs from the uninterrupted "
                                 "run's")

    def row(self) -> str:
        points = f"{len(self.fault_points)}" if self.fault_points else "-"
        return (f"| {self.name} | {self.kills} | {points} | {self.frames_lost} | "
                f"{self.frames_changed} | {self.resume_failures} | "
                f"{self.finished_equal} of {self.finished} |")


# --------------------------------------------------------------------------- campaigns
def random_kills(count: int, ref: Reference, scene: Path, work: Path, rng: random.Random,
                 run_seconds: float) -> Window:
    """``count`` SIGKILLs at random moments: runs, and chains of their resumes."""
    window = Window("random moments (runs and chained --resume)")
    trial = 0
    while window.kills < count:
        out = work / f"random{trial}.h5"
        chain = 1 + (rng.random() < 0.6) * rng.randint(1, 3)  # kills in this chain
        for link in range(chain):
            if window.kills >= count:
                break
            args = ("run", scene, "-o", out, "-q") if link == 0 else \
                ("run", "--resume", scene, "-o", out, "-q")
            before = frames_now(out)
            proc = start(*args)
            deadline = time.monotonic() + rng.uniform(0.0, run_seconds)
            while proc.poll() is None and time.monotonic() < deadline:
                before = max(before, frames_now(out))
                time.sleep(0.003)
            if proc.poll() is not None:
                code, err = finish(proc)
                window.ended_before_kill += 1
                if code != 0:
                    window.resume_failures += link > 0
                    window.problems.append(f"trial {trial} link {link}: exited {code} "
                                           f"before its kill: {err.strip()[-300:]}")
                continue
            kill_group(proc.pid)
            proc.communicate()
            window.kill_judged(ref, out, before, f"trial {trial} link {link}", link > 0)
        window.resume_to_end(ref, scene, out, f"trial {trial}")
        out.unlink(missing_ok=True)
        trial += 1
    return window


def build_faults(work: Path) -> Path | None:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    source = work / "faults_counted.c"
    source.write_text(FAULTS_SOURCE.format(source=REPO / "tests" / "io_faults.c"))
    library = work / "faults_counted.so"
    build = subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(library), str(source),
                            "-ldl"], capture_output=True, text=True)
    if build.returncode != 0:
        raise SystemExit(f"building the fault library failed: {build.stderr.strip()[:300]}")
    return library


def probe_marks(library: Path, scene: Path, out: Path, resume: bool) -> dict:
    """The write counts at the writer's steps in one uninterrupted run (or resume): created,
    frames {k: count once frame k is counted}, close, closed, reopen, reopened."""
    proc = subprocess.run([sys.executable, "-c", PROBE, str(scene), str(out),
                           "resume" if resume else "run"], capture_output=True, text=True,
                          env=faulty_env(library), start_new_session=True,
                          cwd=tempfile.gettempdir(), timeout=300)
    if proc.returncode != 0:
        raise SystemExit(f"the probe run failed ({proc.returncode}): {proc.stderr[-500:]}")
    marks = json.loads(proc.stdout.strip().splitlines()[-1])
    got: dict = {"frames": {}}
    for mark in marks:
        if mark[0] == "frame":
            got["frames"][mark[1]] = mark[2]
        else:
            got.setdefault(mark[0], mark[1])
    return got


def complete_before(frame_ends: dict, at: int) -> int:
    """Frames whose every write came before write ``at`` (the kill comes before it)."""
    return sum(1 for end in frame_ends.values() if end < at)


def points(low: int, high: int, count: int, rng: random.Random) -> list[int]:
    """``count`` writes in ``low..high``: each one once, in random order, before any twice."""
    span = list(range(low, high + 1))
    out = []
    while len(out) < count:
        rng.shuffle(span)
        out += span
    return sorted(out[:count])


def window_kills(per_window: int, ref: Reference, scene: Path, work: Path,
                 rng: random.Random, library: Path) -> list[Window]:
    """``per_window`` kills in each window: a run's creation, first frame and close, and a
    ``--resume``'s repair and reopening and its close (the resumes of files left by runs
    killed at random writes in their middle frames, each file's windows probed)."""
    run = probe_marks(library, scene, work / "probe_run.h5", resume=False)
    frames = run["frames"]
    total = run["closed"]
    counted = work / "count.txt"  # the probe counts the writes `pbf run` makes
    code, err = finish(start("run", scene, "-o", work / "counted.h5", "-q",
                             env=dict(faulty_env(library), PBF_FAULT_COUNT=str(counted))))
    if code != 0 or int(counted.read_text()) != total:
        raise SystemExit(f"`pbf run` made {counted.read_text().strip()} writes, the probe "
                         f"{total} ({code}: {err.strip()[-200:]})")

    def killed_run(name: str) -> tuple[Path, int, dict, int]:
        """A file left by a run killed at a random write of its middle frames, its complete
        frames, the marks of a --resume of it and the write the run was killed at."""
        at = rng.randint(frames[1] + 1, frames[len(frames) - 2])
        path = work / f"{name}.h5"
        code, err = finish(start("run", scene, "-o", path, "-q", env=faulty_env(library, at)))
        if code != -signal.SIGKILL:
            raise SystemExit(f"the kill at write {at} did not happen ({code}): {err[-300:]}")
        probed = work / f"{name}_probe.h5"
        shutil.copy(path, probed)
        return path, complete_before(frames, at), probe_marks(library, scene, probed, True), at

    def kill(window: Window, at: int, out: Path, before: int, resume: bool,
             killed_at: int = 0) -> None:
        args = ("run", "--resume", scene, "-o", out, "-q") if resume else \
            ("run", scene, "-o", out, "-q")
        code, err = finish(start(*args, env=faulty_env(library, at)))
        what = f"{'--resume' if resume else 'run'} killed at write {at}"
        if code != -signal.SIGKILL:
            window.problems.append(f"{what}: not killed (exit {code}): {err.strip()[-200:]}")
            return
        window.fault_points.add((killed_at, at))
        window.kill_judged(ref, out, before, what, resume)
        window.resume_to_end(ref, scene, out, what)
        out.unlink(missing_ok=True)

    windows = []
    for name, low, high in (("a run's creation (its layout)", 1, run["created"]),
                            ("a run's first frame (to its placing at the path)",
                             run["created"] + 1, frames[0]),
                            ("a run's close", run["close"] + 1, total)):
        window = Window(f"{name}: writes {low}-{high}")
        for i, at in enumerate(points(low, high, per_window, rng)):
            kill(window, at, work / f"w{len(windows)}_{i}.h5", complete_before(frames, at),
                 resume=False)
        windows.append(window)
    for name, low_mark, high_mark in (("a --resume's repair and reopening", "reopen",
                                       "reopened"),
                                      ("a --resume's close", "close", "closed")):
        window = Window(name)
        for i in range(per_window):
            out, before, marks, cut = killed_run(f"w{len(windows)}_{i}")
            at = rng.randint(marks[low_mark] + 1, marks[high_mark])
            kill(window, at, out, len(frames) if low_mark == "close" else before, resume=True,
                 killed_at=cut)
        windows.append(window)
    return windows


def campaign(random_count: int, per_window: int, seed: int, work: Path) -> list[Window]:
    import pbfcli.cli  # noqa: F401 (the reader's imports, once)

    rng = random.Random(seed)
    scene = work / "scene.toml"
    scene.write_text(SCENE)
    reference = work / "reference.h5"
    began = time.monotonic()
    code, err = finish(start("run", scene, "-o", reference, "-q"))
    if code != 0:
        raise SystemExit(f"the reference run failed: {err.strip()}")
    run_seconds = time.monotonic() - began
    ref = Reference(reference)
    windows = [random_kills(random_count, ref, scene, work, rng, run_seconds)]
    library = build_faults(work)
    if library is None:
        print("no C compiler: the window kills are left out", file=sys.stderr)
    else:
        windows += window_kills(per_window, ref, scene, work, rng, library)
    return windows


def report(windows: list[Window]) -> str:
    lines = ["| window | kills | distinct kill points | frames lost | frames changed | "
             "resume failures | finished files equal to the uninterrupted run's |",
             "|---|---|---|---|---|---|---|"]
    lines += [w.row() for w in windows]
    total = sum(w.kills for w in windows)
    lines.append(f"{total} kills in all ({sum(w.resume_kills for w in windows)} of a --resume, "
                 f"{sum(w.kills_with_frames for w in windows)} of a process whose file held "
                 "complete frames); random moments that came after the process ended (not "
                 f"counted as kills): {windows[0].ended_before_kill}")
    for w in windows:
        lines += [f"problem ({w.name}): {p}" for p in w.problems[:20]]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=50, help="kills at random moments")
    parser.add_argument("--per-window", type=int, default=10, help="kills in each window")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--work", type=Path, default=None, help="folder to work in (kept)")
    parser.add_argument("--json", type=Path, default=None, help="write the counts here")
    args = parser.parse_args(argv)
    own = args.work is None
    work = Path(tempfile.mkdtemp(prefix="pbf-kills-")) if own else args.work
    work.mkdir(parents=True, exist_ok=True)
    try:
        windows = campaign(args.random, args.per_window, args.seed, work)
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)
    print(report(windows))
    if args.json:
        args.json.write_text(json.dumps([{**asdict(w), "fault_points": sorted(w.fault_points)}
                                         for w in windows], indent=2))
    bad = any(w.frames_lost or w.frames_changed or w.resume_failures or w.problems or
              w.finished_equal != w.finished for w in windows)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
