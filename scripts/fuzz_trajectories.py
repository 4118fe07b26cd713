"""Damaged trajectories against `pbf info`, `pbf run --resume` and the reader.

Usage: python scripts/fuzz_trajectories.py [--files 1000] [--seed 1] [--timeout 30]
       [--kills 8] [--render-every 20] [--work DIR] [--log FILE.jsonl]

Makes a small trajectory run to the end and several left by runs killed (SIGKILL) at random
moments, then damages copies of them (byte flips, zeroed blocks, truncations) and gives each
damaged copy to

- ``pbf info --json``: it must end within the time limit with exit 0, 1 or 2, and every frame
  it reports as verified must be the uninterrupted run's frame;
- the reader (:class:`pbfcli.Trajectory`, what ``pbf render`` reads through): every frame, field,
  time and metric it returns must be the uninterrupted run's;
- ``pbf run --resume``: exit 0 only with the very file an uninterrupted run writes; a refusal
  (exit 2) leaves the file byte for byte as it was; after a failure (exit 1) the reader still
  returns nothing wrong;
- ``pbf render`` (a GIF of three frames, every ``--render-every``-th file): it must end within
  the time limit with exit 0, 1 or 2.

Each command runs in a child forked from this process, which has pbfcli imported already (the
command's own time, without the interpreter's start). The child leads a session (process group)
of its own: at the time limit the whole group is killed, the processes the command forked
(pbf checks a file in a forked child) with it, and the command counts as a hang. Prints the
hangs, crashes (an exit other than 0, 1, 2, an "internal error", an error of more than one
line) and silently wrong results found, the exit codes per command and the longest time a
command took, and exits 1 if any hang, crash or wrong result was found.
tests/test_trajectory_fuzz.py runs a small sample of it.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

#: a run of 216 particles and 31 frames: small, so that damage lands in metadata often
SCENE = """
[simulation]
steps = 60
dt = 0.004
iterations = 4
precision = "float64"
backend = "cpu"

[fluid]
spacing = 0.05

[[fluid.block]]
min = [0.0, 0.0, 0.0]
max = [0.3, 0.3, 0.3]

[domain]
max = [0.6, 0.6, 0.3]

[output]
fps = 125
"""
KINDS = ("flip", "zero", "truncate")


# --------------------------------------------------------------------------- commands
@dataclass
class Outcome:
    rc: int | None  # None: killed at the time limit
    seconds: float
    out: str = ""
    err: str = ""


def in_child(work, timeout: float) -> Outcome:
    """``work()`` (its return value the exit status) in a forked child that leads a process
    group of its own, its output captured; the whole group killed after ``timeout`` seconds
    (then ``rc`` is None), and whatever of it outlived the child once it ended."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.monotonic()
        pid = os.fork()
        if pid == 0:
            code = 70
            try:
                os.setsid()  # as start_new_session: the group is this child and all it forks
                os.dup2(out.fileno(), 1)
                os.dup2(err.fileno(), 2)
                code = work()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException:  # noqa: BLE001 (a traceback is itself a finding)
                import traceback
                traceback.print_exc()
                code = 71
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        rc = None
        while time.monotonic() - start < timeout:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                rc = os.waitstatus_to_exitcode(status)
                break
            time.sleep(0.005)
        else:
            kill_group(pid)
            os.waitpid(pid, 0)
        seconds = time.monotonic() - start
        kill_group(pid)  # a grandchild left running after the child ended
        out.seek(0)
        err.seek(0)
        return Outcome(rc, seconds, out.read().decode("utf-8", "replace"),
                       err.read().decode("utf-8", "replace"))


def kill_group(pgid: int) -> None:
    """SIGKILL every process of the process group ``pgid`` (none left: nothing to do)."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def pbf(*args, timeout: float) -> Outcome:
    """``pbf ARGS`` in a forked child."""
    def work():
        from pbfcli.cli import main
        return main([str(a) for a in args], prog_name="pbf", standalone_mode=True) or 0
    return in_child(work, timeout)


# --------------------------------------------------------------------------- files
def make_sources(work: Path, kills: int, rng: random.Random) -> tuple[Path, Path, list[Path]]:
    """(scene, the uninterrupted run's file, [that file and the files of killed runs])."""
    scene = work / "scene.toml"
    scene.write_text(SCENE)
    reference = work / "reference.h5"
    run = subprocess.Popen([sys.executable, "-m", "pbfcli.cli", "run", str(scene), "-o",
                            str(reference), "-q"], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = run.communicate(timeout=300)
    finally:
        kill_group(run.pid)
    if run.returncode != 0:
        raise SystemExit(f"the reference run failed: {err.strip()}")
    sources = [reference]
    for i in range(kills):
        out = work / f"killed{i}.h5"
        proc = subprocess.Popen([sys.executable, "-m", "pbfcli.cli", "run", str(scene), "-o",
                                 str(out), "-q"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        wait_frames = rng.randrange(0, 31)
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if out.exists() and _frames(out) >= wait_frames:
                break
            time.sleep(0.002)
        time.sleep(rng.uniform(0, 0.01))
        kill_group(proc.pid)
        proc.wait()
        if out.exists():
            sources.append(out)
    return scene, reference, sources


def _frames(path: Path) -> int:
    try:
        with h5py.File(path, "r", swmr=True) as f:
            return int(f["pbf/frames_complete"][()])
    except Exception:  # noqa: BLE001 (being created)
        return -1


def damage(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """A damaged copy of a file's bytes and what was done to it."""
    kind = rng.choice(KINDS)
    raw = bytearray(data)
    if kind == "flip":
        flips = rng.randint(1, 8)
        where = sorted(rng.randrange(len(raw)) for _ in range(flips))
        for i in where:
            raw[i] ^= 1 << rng.randrange(8) if rng.random() < 0.5 else rng.randrange(1, 256)
        return bytes(raw), f"flip {flips} byte(s) at {where[:3]}..."
    if kind == "zero":
        size = rng.choice((16, 64, 512, 4096, 8192))
        at = rng.randrange(max(1, len(raw) - size))
        raw[at:at + size] = bytes(len(raw[at:at + size]))
        return bytes(raw), f"zero {size} bytes at {at}"
    at = rng.randrange(len(raw))
    return bytes(raw[:at]), f"truncate to {at} of {len(raw)} bytes"


# --------------------------------------------------------------------------- judging
@dataclass
class Reference:
    """The uninterrupted run's frames, times and metrics."""

    path: Path
    n: int
    points: np.ndarray
    fields: dict
    times: np.ndarray
    metrics: dict
    datasets: dict

    @classmethod
    def load(cls, path: Path) -> "Reference":
        from pbfcli import Trajectory
        with Trajectory(path) as traj:
            n, frames = traj.n_particles, traj.n_frames
            points = np.stack([traj.positions(k) for k in range(frames)])
            fields = {name: np.stack([traj.field(name, k) for k in range(frames)])
                      for name in traj.fields}
            times, metrics = traj.times, traj.metrics()
        return cls(path, n, points, fields, times, metrics, datasets(path))


def datasets(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r", locking=False) as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return out


def differing(path: Path, ref: Reference) -> list[str]:
    """The datasets of ``path`` that are not the uninterrupted run's."""
    got = datasets(path)
    return sorted(k for k in set(got) | set(ref.datasets)
                  if k not in got or k not in ref.datasets or not same(got[k], ref.datasets[k]))


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and \
        a.tobytes() == b.tobytes()


def wrong_reads(path: Path, ref: Reference) -> list[str]:
    """What the reader returns from ``path`` that is not the uninterrupted run's (empty: all it
    returned was right, or it refused)."""
    from pbfcli import Trajectory
    from pbfcli.errors import InputError

    wrong = []
    try:
        with Trajectory(path) as traj:
            frames = traj.n_frames
            if frames > len(ref.times):
                return [f"{frames} frames, the run wrote {len(ref.times)}"]
            for k in range(frames):
                for name, get, want in [("positions", lambda: traj.positions(k),
                                         ref.points[k])] + \
                        [(f, lambda f=f: traj.field(f, k), ref.fields[f][k])
                         for f in traj.fields if f in ref.fields]:
                    try:
                        if not same(get(), want):
                            wrong.append(f"frame {k} {name}")
                    except InputError:
                        pass
            for name, get, want in (("times", lambda: traj.times, ref.times[:frames]),
                                    ("metrics", lambda: traj.metrics(), None)):
                try:
                    value = get()
                except InputError:
                    continue
                if want is not None and not same(value, want):
                    wrong.append(name)
                if want is None:
                    wrong += [f"metric {m}" for m in value
                              if not same(value[m], ref.metrics[m][:frames])]
            if frames:
                try:
                    step, x, v = traj.resume_state()
                except InputError:
                    pass
                else:
                    k = frames - 1
                    world = (x.astype(np.float64) + traj.origin).astype(x.dtype)
                    if step != int(ref.metrics["step"][k]) or not same(world, ref.points[k]) \
                            or ("velocity" in ref.fields and not same(v, ref.fields["velocity"][k])):
                        wrong.append("resume state")
    except InputError:
        pass
    return wrong


def wrong_info(text: str, ref: Reference) -> list[str]:
    """What `pbf info --json` claims as verified that is not the uninterrupted run's."""
    try:
        info = json.loads(text)
    except ValueError:
        return []
    verified = info.get("frames_verified", info.get("frames", 0)) or 0
    if verified > len(ref.times):
        return [f"{verified} frames verified, the run wrote {len(ref.times)}"]
    wrong = []
    if info.get("n_particles") not in (None, ref.n):
        wrong.append(f"{info['n_particles']} particles, the run has {ref.n}")
    if verified and info.get("time") is not None and info["time"] != ref.times[verified - 1]:
        wrong.append(f"time {info['time']} of frame {verified - 1}")
    for name, summary in (info.get("metrics") or {}).items():
        values = ref.metrics[name][:verified]
        if not len(values):
            continue
        finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
        for key, want in (("first", values[0]), ("last", values[-1]),
                          ("min", finite.min() if len(finite) else None),
                          ("max", finite.max() if len(finite) else None)):
            got = summary.get(key)
            if want is None or (got is None and not np.isfinite(want)):
                continue  # info gives a value that is not a number as null
            if got is None or got != want.item():
                wrong.append(f"metric {name} {key}")
    return wrong


@dataclass
class Tally:
    files: int = 0
    hangs: list = field(default_factory=list)
    crashes: list = field(default_factory=list)
    wrong: list = field(default_factory=list)
    longest: tuple = (0.0, "")
    exits: dict = field(default_factory=dict)
    slowest: dict = field(default_factory=dict)  # {command: its longest time}
    log: object = None  # a text file: one JSON line per command run

    def took(self, what: str, outcome: Outcome, case: str):
        if outcome.seconds > self.longest[0]:
            self.longest = (outcome.seconds, f"{what} on {case}")
        self.slowest[what] = max(self.slowest.get(what, 0.0), outcome.seconds)
        self.exits[(what, outcome.rc)] = self.exits.get((what, outcome.rc), 0) + 1
        if self.log is not None:
            self.log.write(json.dumps({"command": what, "case": case, "rc": outcome.rc,
                                       "seconds": round(outcome.seconds, 3),
                                       "stderr": outcome.err.strip()[-400:]}) + "\n")
        if outcome.rc is None:
            self.hangs.append(f"{what} on {case}")
        elif outcome.rc not in (0, 1, 2):
            tail = (outcome.err.strip().splitlines() or ["no output"])[-1]
            self.crashes.append(f"{what} on {case}: exit {outcome.rc}: {tail}")
        elif "internal error" in outcome.err:
            self.crashes.append(f"{what} on {case}: {outcome.err.strip()[-300:]!r}")
        elif outcome.rc != 0 and len([line for line in outcome.err.strip().splitlines()
                                      if not line.startswith("pbf: warning:")]) > 1:
            # one error line; a warning said before it (a resume cutting back) is its own line
            self.crashes.append(f"{what} on {case}: more than one line: {outcome.err[-300:]!r}")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else "missing"


def check_one(i: int, source: Path, scene: Path, ref: Reference, work: Path,
              rng: random.Random, timeout: float, tally: Tally, render: bool = False) -> None:
    data, what = damage(source.read_bytes(), rng)
    case = f"#{i} {source.name}: {what}"
    bad = work / f"bad{i}.h5"
    bad.write_bytes(data)
    tally.files += 1

    info = pbf("info", "--json", bad, timeout=timeout)
    tally.took("info", info, case)
    if info.rc in (0, 2):
        tally.wrong += [f"info on {case}: {w}" for w in wrong_info(info.out, ref)]

    reader = in_child(lambda: print(json.dumps(wrong_reads(bad, ref))) or 0, timeout)
    tally.took("reader", reader, case)
    if reader.rc == 0:
        tally.wrong += [f"reader on {case}: {w}" for w in json.loads(reader.out or "[]")]

    if render:
        movie = work / f"bad{i}.gif"
        tally.took("render", pbf("render", bad, "-o", movie, "--frames", "0:3", "--size",
                                 "64x48", "-q", timeout=timeout), case)
        movie.unlink(missing_ok=True)

    before = sha256(bad)
    resume = pbf("run", "--resume", scene, "-o", bad, "-q", timeout=timeout)
    tally.took("resume", resume, case)
    if resume.rc == 0:
        compared = in_child(lambda: print(json.dumps(differing(bad, ref))) or 0, timeout)
        tally.took("compare", compared, case + " after its resume")
        differ = json.loads(compared.out) if compared.rc == 0 else \
            [f"the file does not read back ({(compared.err.strip().splitlines() or ['?'])[-1]})"]
        if differ:
            tally.wrong.append(f"resume on {case}: exit 0, datasets differ: {differ[:4]}")
    elif resume.rc == 2 and sha256(bad) != before:
        tally.wrong.append(f"resume on {case}: refused (exit 2) but changed the file "
                           f"({resume.err.strip()[:200]})")
    elif resume.rc == 1:
        after = in_child(lambda: print(json.dumps(wrong_reads(bad, ref))) or 0, timeout)
        tally.took("reader", after, case + " after a failed resume")
        if after.rc == 0:
            tally.wrong += [f"reader after resume on {case}: {w}"
                            for w in json.loads(after.out or "[]")]
    bad.unlink(missing_ok=True)
    for lock in work.glob(f".bad{i}.h5*"):
        lock.unlink()


def fuzz(files: int, seed: int = 1, timeout: float = 30.0, kills: int = 8,
         work: Path | None = None, progress=None, render_every: int = 0,
         log=None) -> Tally:
    """Damage ``files`` copies of trajectories and judge what pbf makes of each (see above)."""
    import pbfcli.backends.numpy_backend  # noqa: F401 (imported once, not in every child)
    import pbfcli.cli  # noqa: F401
    import pbfcli.run  # noqa: F401

    rng = random.Random(seed)
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="pbf-fuzz-")) if own else Path(work)
    work.mkdir(parents=True, exist_ok=True)
    try:
        scene, reference, sources = make_sources(work, kills, rng)
        ref = Reference.load(reference)
        tally = Tally(log=log)
        pristine = work / "pristine"
        pristine.mkdir(exist_ok=True)
        copies = []
        for s in sources:  # the damaged copies are made of these, never of a file resumed
            copies.append(pristine / s.name)
            shutil.copy(s, copies[-1])
        for i in range(files):
            check_one(i, copies[i % len(copies)], scene, ref, work, rng, timeout, tally,
                      render=bool(render_every) and i % render_every == 0)
            if progress:
                progress(i + 1, tally)
        return tally
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


def report(tally: Tally) -> str:
    lines = [f"{tally.files} damaged files; hangs {len(tally.hangs)}, crashes "
             f"{len(tally.crashes)}, silently wrong {len(tally.wrong)}; longest command "
             f"{tally.longest[0]:.2f} s ({tally.longest[1]})"]
    exits = ", ".join(f"{what} exit {rc}: {n}" for (what, rc), n in
                      sorted(tally.exits.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))))
    lines.append(f"exits: {exits}")
    lines.append("longest per command: " + ", ".join(f"{what} {seconds:.2f} s" for what, seconds
                                                      in sorted(tally.slowest.items())))
    for title, items in (("hang", tally.hangs), ("crash", tally.crashes),
                         ("wrong", tally.wrong)):
        lines += [f"{title}: {item}" for item in items[:50]]
    return "\n".join(lines[3:] + lines[:3])  # the counts last, where a tail shows them


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--timeout", type=float, default=30.0,
                        help="seconds a command may take before it counts as a hang")
    parser.add_argument("--kills", type=int, default=8, help="killed runs to damage copies of")
    parser.add_argument("--render-every", type=int, default=20,
                        help="render every N-th damaged file too (0: never)")
    parser.add_argument("--work", type=Path, default=None, help="folder to work in (kept)")
    parser.add_argument("--log", type=Path, default=None,
                        help="write one JSON line per command run to this file")
    args = parser.parse_args(argv)

    def progress(done, tally):
        if done % 50 == 0:
            print(f"{done} files: hangs {len(tally.hangs)}, crashes {len(tally.crashes)}, "
                  f"wrong {len(tally.wrong)}, longest {tally.longest[0]:.2f} s", flush=True)

    with open(args.log, "w") if args.log else contextlib.nullcontext() as log:
        tally = fuzz(args.files, args.seed, args.timeout, args.kills, args.work, progress,
                     args.render_every, log)
    print(report(tally))
    return 1 if tally.hangs or tally.crashes or tally.wrong else 0


if __name__ == "__main__":
    sys.exit(main())
