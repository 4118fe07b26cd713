"""The ``pbf`` command: parse, call the API, print, exit codes. Nothing below imports this."""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import os
import signal
import sys
import tempfile
import threading
import traceback

import click

from . import __version__
from .errors import PbfError, one_line
from .extras import EXTRA_OF, MissingDependency

_DEBUG = {"on": False}


def _fail(message: str, code: int) -> None:
    from .trajectory import abandoned_files

    click.echo(f"pbf: error: {one_line(message)}", err=True)
    # HDF5's shutdown would repeat the write errors of an abandoned file or crash on them; and
    # once a stop signal came, a second one during the interpreter's shutdown (which gives the
    # signals back to their default) would end the process by that signal instead of this code
    if abandoned_files() or _StopSignals.received:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _writable(folder: str) -> bool:
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _numba_user_cache_folder() -> str | None:
    """Numba's user-wide cache folder (its appdirs' user_cache_dir), read without importing
    Numba (0.4 s) where it is not imported yet; None without Numba."""
    try:
        if "numba" not in sys.modules:
            spec = importlib.util.find_spec("numba")
            path = os.path.join(spec.submodule_search_locations[0], "misc", "appdirs.py")
            source = importlib.util.spec_from_file_location("_numba_appdirs", path)
            appdirs = importlib.util.module_from_spec(source)
            source.loader.exec_module(appdirs)
        else:
            from numba.misc import appdirs
        return appdirs.user_cache_dir(appname="numba")
    except Exception:  # no Numba, or one without appdirs: the temporary folder decides
        return None


def set_numba_cache_folder() -> None:
    """Give Numba a cache folder for the cpu backend's loops where it has none it can write.

    Numba caches in NUMBA_CACHE_DIR when it is set, else beside the module (the package's
    ``backends/__pycache__``), else in the user's cache folder; where none can be written (a
    read-only install and home) the cpu backend would compile its loops in every run, so pbf
    points NUMBA_CACHE_DIR under the temporary folder: the first run compiles, later ones load.
    An environment variable, inherited by the sweep's worker processes; where Numba is already
    imported its setting is changed too.
    """
    numba = sys.modules.get("numba")
    if os.environ.get("NUMBA_CACHE_DIR") or (numba is not None and numba.config.CACHE_DIR):
        return
    if _writable(os.path.join(os.path.dirname(os.path.abspath(__file__)), "backends",
                              "__pycache__")):
        return
    user = _numba_user_cache_folder()
    if user is not None and _writable(user):
        return
    folder = os.path.join(tempfile.gettempdir(), f"pbfcli-numba-{os.getuid()}")
    os.environ["NUMBA_CACHE_DIR"] = folder
    if numba is not None:
        numba.config.CACHE_DIR = folder


@contextlib.contextmanager
def quiet_abandoned_file_errors():
    """Within: h5py's "Can't decrement id ref count" reports are dropped.

    h5py reports one for every object freed after HDF5 failed to write its file (a full disk,
    :func:`pbfcli.trajectory.abandoned_files`): the failure itself is reported once, as a
    RunError, so these only repeat it. Everything else still reaches the hooks in place before.
    Swaps ``sys.unraisablehook`` and ``sys.excepthook`` (Cython prints unraisable errors through
    the latter) for the duration: each ``pbf`` command runs inside it (:func:`handled`), and a
    program of its own that owns its process may too; the library never calls it.
    """
    old_unraisable, old_except = sys.unraisablehook, sys.excepthook

    def unraisable(report):
        if "decrement id ref count" not in str(report.exc_value):
            old_unraisable(report)

    def excepthook(kind, value, tb):
        if "decrement id ref count" not in str(value):
            old_except(kind, value, tb)

    sys.unraisablehook, sys.excepthook = unraisable, excepthook
    try:
        yield
    finally:
        sys.unraisablehook, sys.excepthook = old_unraisable, old_except


def handled(func):
    """Turn every error into one line on stderr and an exit code (2 input, 1 runtime)."""

    @functools.wraps(func)
    @quiet_abandoned_file_errors()  # a failed write is reported once, by its own line
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except PbfError as exc:
            if _DEBUG["on"]:
                traceback.print_exc()
            _fail(str(exc), exc.exit_code)
        except ModuleNotFoundError as exc:
            if _DEBUG["on"]:
                traceback.print_exc()
            if (exc.name or "").split(".")[0] not in EXTRA_OF:
                _fail(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug)", 1)
            missing = MissingDependency(exc.name, f"pbf {func.__name__}")
            _fail(str(missing), missing.exit_code)
        except KeyboardInterrupt as exc:
            _fail(f"{exc or 'interrupted (SIGINT)'}; complete frames are kept", 130)
        except MemoryError:
            if _DEBUG["on"]:
                traceback.print_exc()
            _fail("out of memory; use a larger fluid.spacing or fewer particles", 1)
        except OSError as exc:
            if _DEBUG["on"]:
                traceback.print_exc()
            reason = str(exc.strerror or exc).strip().splitlines()[0]  # HDF5's run over lines
            _fail(f"{reason} ({exc.filename or 'I/O'}); complete frames are kept", 1)
        except Exception as exc:  # a bug: still one line, the traceback behind --debug
            if _DEBUG["on"]:
                traceback.print_exc()
            _fail(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug)", 1)

    return wrapper


class _StopSignals:
    """``run_scene``'s ``stop`` for ``pbf run``: SIGTERM (a batch system's kill) and SIGINT
    (Ctrl-C) stop the run like an interrupt, the file marked interrupted, exit 130.

    Taken over when the command starts, before any work, so that a signal during start-up, a
    resume's checks or its reopening of the file is recorded like one mid-run: the run stops at
    its next frame boundary, or before its first frame. The handler only records the signal.
    Raising from the handler itself could land inside an interpreter callback (a weakref's),
    where the exception is printed and dropped and the run would go on to exit 0; or inside
    HDF5's writing of the file. A plain flag, not a threading.Event: a second signal arriving
    while Event.set holds its lock would deadlock. Once a signal came the process is ending: the
    handlers stay, so that a second signal is recorded too and nothing cuts the closing of the
    file short, and the process ends by ``os._exit`` (see :func:`_fail`).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)
    received = False  # whether this process got a stop signal

    def __init__(self):
        self.reason: str | None = None  # the file's message and the error line, once set
        self.old = {}

    def is_set(self) -> bool:
        return self.reason is not None

    def _handler(self, signum, frame):
        if self.reason is None:
            self.reason = f"interrupted ({signal.Signals(signum).name})"
        _StopSignals.received = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # only it may set handlers
            self.old = {s: signal.signal(s, self._handler) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc):
        if not self.is_set():
            for number, handler in self.old.items():
                signal.signal(number, handler)
        return False


def _warn(line: str) -> None:
    """A warning: one line on stderr, as every warning of pbf is."""
    click.echo(f"pbf: warning: {one_line(line)}", err=True)


class _Commands(click.Group):
    """pbf's command group: click's own refusals (an unknown option, a missing argument, a
    value out of range) are one line and exit 2 like every other error of pbf. Numba's cache
    folder is set first (:func:`set_numba_cache_folder`); each command runs inside
    :func:`quiet_abandoned_file_errors` (:func:`handled`)."""

    def main(self, args=None, prog_name=None, **extra):
        extra.pop("standalone_mode", None)
        set_numba_cache_folder()
        try:
            code = super().main(args, prog_name, standalone_mode=False, **extra)
        except click.ClickException as exc:
            command = exc.ctx.command_path if getattr(exc, "ctx", None) else "pbf"
            help_hint = f" ('{command} --help' lists them)" if isinstance(
                exc, click.NoSuchOption) and not exc.possibilities else ""
            _fail(f"{command}: {exc.format_message()}{help_hint}",
                  2 if isinstance(exc, click.UsageError) else exc.exit_code)
        except click.Abort:  # Ctrl-C while click parsed the command line
            _fail("interrupted (SIGINT)", 130)
        sys.exit(code if isinstance(code, int) else 0)


@click.group(name="pbf", cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="pbf")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
@click.pass_context
def main(ctx, debug: bool) -> None:
    """pbf: Position Based Fluids simulator (Macklin & Müller 2013)."""
    _DEBUG["on"] = debug
    if ctx.invoked_subcommand == "run":  # its stop signals, from before any of its work
        ctx.meta["pbf.stop"] = ctx.with_resource(_StopSignals())


_scene_arg = click.argument("scene", type=click.Path(dir_okay=True, path_type=str))
_set_opt = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                        help="Override a scene key, e.g. --set fluid.spacing=0.05 (repeatable).")


_output_opt = click.option("-o", "--output", type=click.Path(path_type=str),
                           help="Trajectory file (.h5, .hdf5, .hdf or .vtkhdf).")
_backend_opt = click.option(
    "--backend", type=click.Choice(["auto", "gpu", "cpu", "numpy"]), default=None,
    help="Override simulation.backend (numpy: the NumPy/SciPy reference; cpu: Numba on every "
         "core, NUMBA_NUM_THREADS threads if set).")
_overwrite_opt = click.option("--overwrite", is_flag=True, help="Replace an existing output file.")
_resume_opt = click.option("--resume", is_flag=True,
                           help="Continue the output file of an interrupted run of the same "
                                "scene from its last complete frame.")


@main.command()
@_scene_arg
@_output_opt
@_set_opt
@_backend_opt
@_overwrite_opt
@_resume_opt
@click.option("--explain", is_flag=True, help="Print the resolved scene and stages, then exit.")
@click.option("--quiet", "-q", is_flag=True,
              help="Print nothing but errors, warnings and the summary (no progress bar).")
@handled
def run(scene, output, overrides, backend, overwrite, resume, explain, quiet):
    """Simulate SCENE (.toml or .yaml) and stream an HDF5 trajectory."""
    from .run import explain as explain_scene, format_summary, process_started, run_scene
    from .scene import load_scene

    loaded = load_scene(scene, overrides)
    if explain:
        click.echo(explain_scene(loaded, backend, started=process_started()))
        return
    summary = run_scene(loaded, output, overwrite=overwrite, backend=backend,
                        progress=not quiet, resume=resume, started=process_started(),
                        stop=click.get_current_context().meta["pbf.stop"], on_warning=_warn)
    if not quiet:
        click.echo(summary.backend_reason, err=True)
    click.echo(format_summary(summary))
    if summary.accuracy_warning:
        _warn(summary.accuracy_warning)


@main.command()
@_scene_arg
@_output_opt
@_set_opt
@_backend_opt
@_overwrite_opt
@_resume_opt
@handled
def validate(scene, output, overrides, backend, overwrite, resume):
    """Check SCENE (or a sweep file) as `pbf run` (or `pbf sweep`) would, without simulating:
    every check `pbf run` makes with the same options before its first step."""
    from .errors import plural
    from .run import check_run
    from .scene import load_scene
    from .sweep import check_sweep, is_sweep_file

    if is_sweep_file(scene):
        if overrides or output or backend or overwrite or resume:
            from .errors import InputError
            raise InputError(f"{scene!r} is a sweep file; put overrides in its set list "
                             "(validate takes no run options for it)")
        spec = check_sweep(scene)
        click.echo(f"{scene}: valid sweep ({plural(len(spec.variants()), 'variant')} and a "
                   f"reference of {spec.scene.name})")
        return
    plan = check_run(load_scene(scene, overrides), output, overwrite=overwrite,
                     backend=backend, resume=resume)
    for line in plan.warnings:
        _warn(line)
    click.echo(f"{scene}: valid ({plural(plan.n_particles, 'particle')})")


def _surface_options(func):
    """The surface reconstruction's options, shared by render and export (None: the scene's)."""
    options = [
        click.option("--surface", is_flag=True,
                     help="The fluid's surface, reconstructed per frame (splashsurf)."),
        click.option("--particles", is_flag=True,
                     help="With --surface: the particles too."),
        click.option("--iso", "iso_value", type=float, default=None,
                     help="Surface level of the colour field (default 0.6; lower is fatter)."),
        click.option("--cube-size", type=float, default=None,
                     help="Marching-cubes cell, in particle radii (default 0.75)."),
        click.option("--smoothing-length", type=float, default=None,
                     help="SPH smoothing length, in particle radii (default: the scene's "
                          "h / spacing)."),
        click.option("--mesh-smoothing", "smoothing_iterations", type=int, default=None,
                     help="Weighted Laplacian smoothing passes over the mesh (default 25)."),
        click.option("--particle-radius", type=float, default=None,
                     help="Particle radius in m (default: half the scene's spacing)."),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _surface_params(kwargs) -> dict:
    names = ("iso_value", "cube_size", "smoothing_length", "smoothing_iterations",
             "particle_radius")
    return {name: kwargs.pop(name) for name in names}


@main.command()
@click.argument("trajectory", type=click.Path(path_type=str))
@click.option("-o", "--output", type=click.Path(path_type=str), default=None,
              help="movie.mp4 (default: beside TRAJECTORY), movie.gif, frame.png (one frame) "
                   "or a folder/ of numbered PNGs.")
@click.option("--frames", default=None, metavar="A:B:C",
              help="Frames to render, a Python slice (e.g. 0:100:2, -10:) or one index.")
@click.option("--color-by", default=None, metavar="FIELD",
              help="speed | density | none (default: the scene's render.color_by).")
@click.option("--size", default=None, metavar="WxH", help="Image size in pixels, e.g. 1280x720.")
@click.option("--fps", default=None, metavar="N", help="Playback frames per second (default: "
              "real time).")
@click.option("--camera", default=None, metavar="VIEW", help="iso | front | side | top "
              "(front, side, top: orthographic).")
@_surface_options
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@handled
def render(trajectory, output, frames, color_by, size, fps, camera, surface, particles, quiet,
           **surface_kwargs):
    """Render TRAJECTORY offscreen to an MP4, a GIF or PNG frames."""
    # VTK's EGL window, chosen before VTK creates its first: offscreen without an X server
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    from .render import format_result, render as render_trajectory

    result = render_trajectory(trajectory, output, frames=frames, color_by=color_by, size=size,
                               fps=fps, camera=camera, progress=not quiet, surface=surface,
                               particles=particles,
                               surface_params=_surface_params(surface_kwargs))
    click.echo(format_result(result))


@main.command()
@click.argument("trajectory", type=click.Path(path_type=str))
@click.option("-o", "--output", type=click.Path(path_type=str), default=None,
              help="Folder for the files (default: TRAJECTORY_export beside it).")
@click.option("--frames", default=None, metavar="A:B:C",
              help="Frames to export, a Python slice (e.g. 0:100:2, -10:) or one index.")
@click.option("--format", "fmt", default="ply", show_default=True,
              help="particles: ply | vtp | vtu; surfaces: ply | obj | vtp | vtu.")
@_surface_options
@click.option("--clamp-to-domain", "clamp", is_flag=True,
              help="Surfaces flat on the floor and walls (vertices clamped into the domain).")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@handled
def export(trajectory, output, frames, fmt, surface, particles, clamp, quiet,
           **surface_kwargs):
    """Write frames of TRAJECTORY as files, one a frame (particles, or --surface meshes)."""
    from .export import export as export_trajectory, format_result

    result = export_trajectory(trajectory, output, frames=frames, format=fmt, surface=surface,
                               particles=particles,
                               surface_params=_surface_params(surface_kwargs), clamp=clamp,
                               progress=not quiet)
    click.echo(format_result(result))


@main.command()
@click.option("--counts", default="2k,12k,27k,80k", show_default=True,
              help="Particle counts, comma-separated; k, M and B (or G) suffixes (80k, 1M, 1B).")
@click.option("--backend", type=click.Choice(["auto", "gpu", "cpu", "numpy", "both"]),
              default="auto", show_default=True, help="Where to run; both = cpu and gpu; numpy = "
              "the NumPy/SciPy reference.")
@click.option("--iterations", type=click.IntRange(0, 1000), default=4, show_default=True,
              help="Constraint iterations per step.")
@click.option("--steps", type=click.IntRange(1, 100000), default=100, show_default=True,
              help="Timed steps per count (after an untimed warm-up).")
@click.option("--precision", type=click.Choice(["float32", "float64"]), default="float32",
              show_default=True)
@click.option("--scene", "scene_path", type=str,
              default=None, help="Scene to scale (default: the shipped bench scene, `pbf examples bench`).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=str),
              default=None, help="Also write the rows as JSON to this file.")
@click.option("--end-to-end", is_flag=True, help="Also time `pbf run`'s path: the scene "
              "written with a frame every 10 steps (position, velocity, density).")
@click.option("--repeat", type=click.IntRange(1, 1000), default=1, show_default=True,
              help="Time each count N times: the median, with the min and max.")
@handled
def bench(counts, backend, iterations, steps, precision, scene_path, json_path, end_to_end,
          repeat):
    """Time steps of the bench scene scaled to each particle count."""
    import json

    from .bench import format_jit, format_reference, format_row, parse_counts, run_bench, \
        table_header

    printed = []

    def show(row):
        if not printed:
            click.echo(table_header(end_to_end, repeat))
        printed.append(row)
        click.echo(format_row(row))

    rows = run_bench(parse_counts(counts), backend=backend, precision=precision,
                     iterations=iterations, steps=steps, scene_path=scene_path, progress=show,
                     end_to_end=end_to_end, repeat=repeat)
    if format_jit(rows):
        click.echo(format_jit(rows))
    click.echo("\n" + format_reference())
    if json_path:
        with open(json_path, "w", encoding="utf-8") as fh:
            json.dump([r.as_dict() for r in rows], fh, indent=2)


@main.command()
@click.argument("sweep_file", type=click.Path(path_type=str))
@click.option("--scheduler", metavar="ADDRESS", help="Use a running Dask scheduler.")
@click.option("--workers", type=click.IntRange(1, 1024), help="CPU workers of the embedded "
              "cluster (default: one per core, or one per GPU where there are GPUs).")
@click.option("--gpus", metavar="0,1,...", help="GPUs to use, one worker each.")
@click.option("-o", "--output", type=click.Path(path_type=str), help="Results folder.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@handled
def sweep(sweep_file, scheduler, workers, gpus, output, quiet):
    """Run a grid of scene variants on Dask, each against a converged reference."""
    from .errors import InputError
    from .sweep import run_sweep

    gpu_list = None
    if gpus:
        try:
            gpu_list = [int(g) for g in gpus.split(",") if g.strip()]
        except ValueError:
            raise InputError(f"--gpus {gpus!r}: a comma-separated list of GPU indices") from None
    result = run_sweep(sweep_file, scheduler=scheduler, workers=workers, gpus=gpu_list,
                       output=output, progress=not quiet)
    ok = len(result.rows) - len(result.failed)
    click.echo(f"{ok} variants done ({result.skipped} skipped as already done), "
               f"{len(result.failed)} failed; results in {result.folder}")
    for row in result.failed:
        click.echo(f"failed: {row['variant']}: {row['error']}", err=True)


@main.command()
@click.argument("name", required=False)
@handled
def examples(name):
    """List the shipped example scenes, or print the one called NAME."""
    from .example_listing import format_examples
    from .examples import example_text

    click.echo(example_text(name) if name else format_examples(), nl=not name)


@main.command()
@click.argument("trajectory", type=click.Path(path_type=str))
@click.option("--json", "as_json", is_flag=True, help="Print the information as JSON.")
@handled
def info(trajectory, as_json):
    """Describe TRAJECTORY: scene, backend, frames, complete or interrupted, metrics."""
    import json

    from .info import damage_error, format_info, trajectory_info

    described = trajectory_info(trajectory)
    click.echo(json.dumps(described, indent=2) if as_json else format_info(described))
    if damage_error(described):  # described, and said on stderr: exit 2
        raise damage_error(described)


def _debug_on(ctx, param, value):
    if value:
        _DEBUG["on"] = True


for _command in main.commands.values():  # --debug after the subcommand too: pbf run ... --debug
    _command.params.append(click.Option(["--debug"], is_flag=True, expose_value=False,
                                        is_eager=True, callback=_debug_on,
                                        help="Show tracebacks of errors."))


if __name__ == "__main__":  # pragma: no cover
    main()
