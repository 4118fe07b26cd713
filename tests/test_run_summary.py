"""The run's summary tells this run's own work apart from the file's: after --resume, the
frames written and steps run here, their rate over this process's stepping time, then the
file's total; start-up and the first frame apart from the stepping rate."""

from __future__ import annotations

import inspect
import re
import warnings

import pytest

from pbfcli import loads_scene, run_scene
from pbfcli.errors import plural
from pbfcli.run import RunSummary, RunWarning, format_summary, process_started


class StopAfter:
    """A run's ``stop`` that is set from its ``calls``-th frame boundary on."""

    def __init__(self, calls: int):
        self.calls = calls

    def is_set(self) -> bool:
        self.calls -= 1
        return self.calls < 0


def quiet(line):
    pass


@pytest.fixture
def scene(small_scene_text_factory):
    # 11 frames of 5 steps (fps 50 at dt 0.004)
    return loads_scene(small_scene_text_factory(steps=50, iterations=1, precision="float32")
                       .replace("backend = \"cpu\"", "backend = \"numpy\"")
                       .replace("fps = 125", "fps = 50"))


def test_a_resumed_run_counts_only_its_own_frames_and_steps(scene, tmp_path):
    out = tmp_path / "k.h5"
    with pytest.raises(KeyboardInterrupt):
        run_scene(scene, out, stop=StopAfter(7), on_warning=quiet)
    summary = run_scene(scene, out, resume=True, on_warning=quiet)
    assert summary.frames == 11 and summary.steps == 50  # the file's
    kept = summary.frames - summary.frames_written
    assert 1 <= kept < 11
    assert summary.steps_run == summary.steps - 5 * (kept - 1)  # this process's steps only
    assert summary.ms_per_step == pytest.approx(1e3 * summary.stepping_time / summary.steps_run)
    assert 0 < summary.stepping_time <= summary.wall_time
    line = format_summary(summary)
    assert line.startswith(f"wrote {plural(summary.frames_written, 'frame')} ({kept} to 10) of ")
    assert f": {summary.steps_run} steps in " in line
    assert "the file holds 11 frames, 50 steps" in line


def test_a_fresh_run_reports_start_up_and_first_frame_apart_from_its_rate(scene, tmp_path):
    started = process_started()
    summary = run_scene(scene, tmp_path / "f.h5", on_warning=quiet, started=started)
    assert (summary.frames_written, summary.steps_run) == (11, 50)
    assert not summary.resumed
    assert 0 < summary.startup_time < summary.first_frame_time <= summary.wall_time
    assert summary.startup_time + summary.stepping_time <= summary.wall_time
    line = format_summary(summary)
    assert line.startswith("wrote 11 frames of ")
    assert "the file holds" not in line
    assert re.search(r"start-up \d+\.\d\d s, first frame at \d+\.\d\d s, \d+\.\d\d s in all",
                     line)


def test_the_process_start_lies_before_this_process_ran_python():
    import time

    # the interpreter's start-up and the imports of this test session lie between the two
    assert process_started() < time.perf_counter() - 0.05


def test_explain_says_how_long_start_up_took_to_its_report(cli, tmp_path,
                                                           small_scene_text_factory):
    (tmp_path / "s.toml").write_text(small_scene_text_factory())
    result = cli("run", tmp_path / "s.toml", "--explain")
    assert result.exit_code == 0, result.output
    assert re.search(r"^start-up +\d+\.\d\d s to this report", result.output, re.MULTILINE)


def test_the_summary_counts_one_as_one_and_leaves_the_warning_to_its_caller(scene, tmp_path):
    summary = run_scene(scene, tmp_path / "f.h5", on_warning=quiet)
    one = RunSummary(**{**summary.__dict__, "n_particles": 1, "frames_written": 1,
                        "steps_run": 1, "frames": 1, "accuracy_warning": "too inaccurate"})
    line = format_summary(one)
    assert line.startswith("wrote 1 frame of 1 particle to ") and ": 1 step in " in line
    assert "warning" not in line and "\n" not in line


def test_every_warning_of_a_run_is_its_caller_s(tmp_path):
    """A RunWarning given to Python's warnings names the line that called run_scene, whether
    it is said before the first step (the expected CFL number) or after the run (the speed
    limiter), never a line of pbfcli's own."""
    from tests.test_speed_limit import THROWN

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        call_line = inspect.currentframe().f_lineno + 1
        run_scene(loads_scene(THROWN.format(speed=2 * 0.1 / 0.004)), tmp_path / "thrown.h5")
    ours = [w for w in caught if issubclass(w.category, RunWarning)]
    said = {str(w.message).split(" ", 2)[1] for w in ours}
    assert {"CFL", "speed"} <= said, said  # "expected CFL number ...", "the speed limiter ..."
    assert {(w.filename, w.lineno) for w in ours} == {(__file__, call_line)}
