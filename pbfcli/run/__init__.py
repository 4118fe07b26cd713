"""Running a scene into a trajectory file: the API under ``pbf run``.

One module per job, each importing only those above it in this list (and the layers below
the run layer):

- ``output``: where the trajectory goes, and the paths a run refuses to write
- ``resume``: whether a trajectory may be continued, and the state it continues from
- ``checks``: the checks before the first step (``pbf validate``) and the run's warnings
- ``explanation``: ``pbf run --explain``'s text
- ``frames``: each frame checked, measured and written on a thread of its own
- ``summary``: what a finished run did, and its summary line
- ``out_of_memory``: an out-of-memory error as a one-line RunError
- ``loop``: :func:`run_scene`, from the checks to the summary
"""

from .checks import (RunPlan, RunWarning, accuracy_warning, check_run, expected_speed,
                     particle_count, run_warnings)
from .explanation import explain
from .frames import (RUNAWAY_H_PER_STEP, SPEED_LIMIT_FAIL_FRACTION, SPEED_LIMIT_WARN_FRACTION,
                     FramePipeline, FrameRecord, take_frame, write_frame)
from .loop import run_scene
from .output import (TRAJECTORY_SUFFIXES, check_output_folder, check_output_path,
                     inside_current_folder, output_path)
from .resume import ResumeState
from .summary import RunSummary, format_summary, process_started

__all__ = ["RUNAWAY_H_PER_STEP", "SPEED_LIMIT_FAIL_FRACTION", "SPEED_LIMIT_WARN_FRACTION",
           "TRAJECTORY_SUFFIXES", "FramePipeline", "FrameRecord", "ResumeState", "RunPlan",
           "RunSummary", "RunWarning", "accuracy_warning", "check_output_folder",
           "check_output_path", "check_run", "expected_speed", "explain", "format_summary",
           "inside_current_folder", "output_path", "particle_count", "process_started",
           "run_scene", "run_warnings", "take_frame", "write_frame"]
