"""The `facereg` command line: each command parses options, calls one library function, reports.

User errors (FaceRegError, a bad option value, a full disk, too little memory) print one line
``error: <file or option>: <what is wrong and what to do>`` to stderr and exit with status 2 (3 for
a result that cannot be trusted); progress goes to stderr too. Every command that writes claims its
output first (:func:`facereg.io.outputs.claim_output`: never an input, never another kind of
folder, an existing file only when it is the command's own earlier output or with ``--overwrite``)
and commits it whole (:func:`facereg.io.outputs.staged_output`).

Start-up is kept short: heavy modules (numpy, scipy, trimesh, cv2, rich) are imported inside the
commands that need them.
"""

import contextlib
import errno
import functools
import gc
import math
import os
import re
import signal
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
import typer.core
from typer import _click as click   # typer vendors its own click
from typer._click import exceptions as click_exceptions
from typer._click.globals import get_current_context

from facereg import __version__
from facereg.errors import FaceRegError


class _OneLineErrors(typer.core.TyperGroup):
    """Usage errors (bad or missing option values) as one ``error:`` line, exit status 2; SIGTERM
    interrupts like Ctrl+C, so temporary outputs are removed and workers stopped."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        previous = None
        with contextlib.suppress(ValueError):   # not the main thread: leave signals alone
            previous = signal.signal(signal.SIGTERM, _interrupt)
        # What exists now (the interpreter, typer, this module) lives until the command ends: kept
        # out of the cyclic collector's passes while it runs (a command that imports scipy would
        # otherwise traverse it all again in a full collection, ~40 ms of `landmark`).
        gc.freeze()
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click_exceptions.NoArgsIsHelpError as exc:
            click.echo(exc.format_message())
            result = exc.exit_code
        except click_exceptions.ClickException as exc:
            if not standalone_mode:
                raise
            message = _usage_message(exc)
            click.echo(f"error: {message}", err=True)
            result = exc.exit_code
            words = sys.argv[1:] if args is None else list(args)
            if "--json" in words:     # a script asked for JSON: it gets the error as JSON too
                ctx = getattr(exc, "ctx", None)
                name = " ".join(ctx.command_path.split()[1:]) if ctx is not None else ""
                click.echo(_json_object(name, result, error=message))
        except typer.Abort:
            result = 130
        finally:
            gc.unfreeze()
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        if not standalone_mode:
            return result
        if result == 130 and args is None:
            _exit_interrupted()
        if args is None:
            # The process ends here (the command line's own call, not a test runner's): whatever
            # exists now is kept out of the interpreter's last collections. They would traverse
            # every object of every imported module three times (Py_FinalizeEx), 0.1-0.25 s of a
            # `register` after its outputs are written; objects are still freed as their modules
            # go, atexit handlers and threads are waited for as before.
            gc.freeze()
        sys.exit(result if isinstance(result, int) else 0)


def _exit_interrupted() -> None:
    """Exit 130 now: the command has committed and cleaned up (its finally blocks ran; the atexit
    handlers run here), so the interpreter's teardown of its modules is skipped. Measured after a
    Ctrl+C of `batch` on a loaded machine: 1.3 s of the 2 s it may take to stop."""
    import atexit

    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(130)


_INTEGER = re.compile(r"[+-]?[0-9]+")
_DECIMAL = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")
_typer_runtime_param = getattr(typer.core, "build_runtime_param", None)
try:     # typers that coerce through pydantic (0.29 here); older ones have neither this hook nor the cost
    from typer._coercion import RuntimeParam as _RuntimeParam
except ImportError:
    _RuntimeParam = _typer_runtime_param = None


class _PlainValue(_RuntimeParam or object):
    """Coerce a plain str, Path, int, float or bool parameter without pydantic.

    Typer builds a pydantic TypeAdapter per parameter: importing pydantic and building the adapters
    costs ~0.15 s of every command's start-up. Only values whose result is certain are converted
    here; anything else (a malformed or out-of-range number, a path typer's checks would refuse)
    goes to typer's own coercion, so results and error messages are typer's.
    """

    def __init__(self, descriptor):
        object.__setattr__(self, "parameter_info", descriptor.parameter_info)
        object.__setattr__(self, "annotation", descriptor.annotation)
        object.__setattr__(self, "descriptor", descriptor)

    @staticmethod
    def accepts(descriptor) -> bool:
        info = descriptor.parameter_info
        return (descriptor.annotation in (str, Path, int, float, bool) and descriptor.file_annotation is None
                and info.parser is None and not info.clamp and not info.resolve_path and not info.allow_dash
                and info.path_type is None and info.file_okay and info.dir_okay)

    def _coerce_value(self, value, param, ctx):
        annotation, info = self.annotation, self.parameter_info
        if annotation is bool:
            if isinstance(value, bool):
                return value
        elif annotation is str:
            if type(value) is str:
                return value
        elif annotation is Path:
            if (isinstance(value, Path) or (type(value) is str and value)) and not info.exists and not info.writable:
                path = Path(value)
                if not (info.readable and os.path.exists(path) and not os.access(path, os.R_OK)):
                    return path
        else:   # int or float: the value itself (a default) or a plain decimal string, within range
            if (annotation is float and (info.min is not None or info.max is not None) and type(value) is str
                    and value.strip().lower().lstrip("+-") == "nan"):
                # typer refuses it too, but as "input should be less than or equal to" the bound
                raise click_exceptions.BadParameter(f"{value!r} is not a number", ctx=ctx, param=param)
            number = value if type(value) is annotation else None
            if type(value) is str and (_INTEGER if annotation is int else _DECIMAL).fullmatch(value):
                number = annotation(value)
            if number is not None and (info.min is None or number >= info.min) \
                    and (info.max is None or number <= info.max):
                return number
        return _typer_runtime_param(self.descriptor)._coerce_value(value, param, ctx)


def _runtime_param(descriptor):
    return _PlainValue(descriptor) if _PlainValue.accepts(descriptor) else _typer_runtime_param(descriptor)


if _typer_runtime_param is not None and _RuntimeParam is not None:   # typer.core calls it per parameter
    typer.core.build_runtime_param = _runtime_param


_typer_display_type = getattr(typer.core.TyperOption, "display_type_rich", None)


def _display_type(self, ctx):
    """No type column for an on/off flag (typer would print ``<bool>`` beside ``--overwrite``)."""
    return None if self.is_flag and self.metavar is None else _typer_display_type(self, ctx)


if _typer_display_type is not None:
    typer.core.TyperOption.display_type_rich = _display_type


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _usage_message(exc) -> str:
    message = " ".join(exc.format_message().split()).rstrip(".")
    ctx = getattr(exc, "ctx", None)
    see = f"see `{ctx.command_path} --help`" if ctx is not None else "see --help"
    if isinstance(exc, click_exceptions.MissingParameter):
        return f"{message[:1].lower()}{message[1:]}; {see}"
    if isinstance(exc, click_exceptions.BadParameter) and exc.param is not None:
        name = max(exc.param.opts, key=len) if exc.param.opts else exc.param.human_readable_name
        message = message.split(": ", 1)[-1] if message.startswith("Invalid value") else message
        return f"{name}: {message[:1].lower()}{message[1:]}; {see}"
    return f"{message[:1].lower()}{message[1:]}; {see}"


app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, cls=_OneLineErrors,
                  help="Raw textured 3D face scans to animated faces (structural registration).")
data_app = typer.Typer(no_args_is_help=True, help="Sample data and the synthetic scan database.")
evaluate_app = typer.Typer(no_args_is_help=True, help="Measure landmarking, registration, transfer.")
mpeg4_app = typer.Typer(no_args_is_help=True, help="MPEG-4 parametric animation.")



class _LazyConsole:
    """A rich Console made on first use (importing rich costs start-up time)."""

    def __init__(self, **options):
        self._options = options
        self._console = None

    @property
    def console(self):
        if self._console is None:
            from rich.console import Console

            self._console = Console(**self._options)
        return self._console

    def print(self, *args, **kwargs):
        if self._options.get("stderr") and not _script_message(" ".join(str(a) for a in args)):
            return
        if (self._console is None and all(type(a) is str for a in args) and self._options.get("soft_wrap")
                and not self._options.get("markup", True) and not self._options.get("highlight", True)
                and not kwargs.get("markup") and not kwargs.get("highlight")
                and set(kwargs) <= {"markup", "highlight"}):
            # Plain unwrapped text: what rich would print, without importing rich (~0.1 s).
            stream = sys.stderr if self._options.get("stderr") else sys.stdout
            stream.write(" ".join(args) + "\n")
            stream.flush()
            return
        self.console.print(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.console, name)


err = _LazyConsole(stderr=True, soft_wrap=True, markup=False, highlight=False)
out = _LazyConsole(soft_wrap=True, markup=False, highlight=False)   # plain, unwrapped: read by scripts

UnitOption = Annotated[Optional[str], typer.Option("--unit", help="Unit of the input mesh: m, cm, mm "
                                                   "or um (guessed from its size when omitted).")]


#: Errors of the system rather than of the code: the user can act on them (free space, permissions).
_USER_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.EISDIR,
                errno.ENOTDIR, errno.ENOENT, errno.ENAMETOOLONG, errno.EFBIG, errno.EMFILE, errno.EEXIST,
                errno.ENOTEMPTY, errno.ELOOP, errno.EIO}


def _say(line: str) -> None:
    line = " ".join(line.split())
    if not _script_message(line):
        return
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


# ----- --json and --quiet on every command ----------------------------------------------------------
# Every command gets both options from `_add_script_options(app)` at the bottom of this module (after
# the last `add_typer`): nothing to do in a new command. What a command reports as text is collected
# as it is printed (stderr lines through `err.print` / `_say`: "messages"; stdout: "output"), and a
# command adds structured results with `report_fields(key=value)`. With --json, stdout is exactly one JSON
# object: {"command", "ok", "exit_code", ["error"], "messages", ["output"], **report}; with --quiet,
# stderr carries only the error line (no progress, no summary). See DEVELOPING.md.
class _Script:
    """The options and the collected report of the command being run."""

    def __init__(self, command: str, *, as_json: bool, quiet: bool):
        self.command, self.as_json, self.quiet = command, as_json, quiet
        self.fields: dict = {}
        self.messages: list[str] = []
        self.error: str | None = None


_script: Optional[_Script] = None


def report_fields(**fields) -> None:
    """Add structured results (JSON-able values) to the command's ``--json`` object."""
    if _script is not None:
        _script.fields.update(fields)


def _script_message(line: str) -> bool:
    """Record a line the command says on stderr; False when --quiet silences it (errors never)."""
    if _script is None:
        return True
    if line.startswith("error: "):
        _script.error = line[len("error: "):]
        return True
    _script.messages.append(line)
    return not _script.quiet


def _json_object(command: str, exit_code: int, *, error=None, messages=(), output="", fields=None) -> str:
    import json

    result = {"command": command, "ok": exit_code == 0, "exit_code": exit_code}
    if error is not None:
        result["error"] = error
    result["messages"] = list(messages)
    if output.strip():
        result["output"] = output.rstrip("\n").splitlines()
    result.update(fields or {})
    # numpy arrays and scalars as lists and numbers, anything else (paths) as text
    return json.dumps(result, default=lambda value: value.tolist() if hasattr(value, "tolist") else str(value))


def _with_script_options(function):
    """`function` (a command) with ``--json`` and ``--quiet`` added to its options."""
    import inspect

    signature = inspect.signature(function, eval_str=True)
    extra = [inspect.Parameter("script_json", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=Annotated[
                 bool, typer.Option("--json", help="Print one JSON object on stdout with what the command "
                                    "reports (and any error); nothing else on stdout.")]),
             inspect.Parameter("script_quiet", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=Annotated[
                 bool, typer.Option("--quiet", help="Say nothing on stderr but an error (no progress, no "
                                    "summary).")])]

    @functools.wraps(function)
    def command(*args, script_json: bool = False, script_quiet: bool = False, **kwargs):
        global _script
        import io

        ctx = get_current_context(silent=True)
        name = " ".join(ctx.command_path.split()[1:]) if ctx is not None else function.__name__
        state = _Script(name, as_json=script_json, quiet=script_quiet)
        previous, _script = _script, state
        stdout, captured = sys.stdout, io.StringIO()
        console_quiet = err.console.quiet if script_quiet else None
        if script_quiet:
            err.console.quiet = True      # progress bars too
        exit_code = 0
        try:
            with contextlib.redirect_stdout(captured) if script_json else contextlib.nullcontext():
                function(*args, **kwargs)
        except typer.Exit as exc:
            exit_code = exc.exit_code
            raise
        except typer.Abort:
            exit_code = 130
            raise
        except BaseException as exc:      # a bug: its traceback follows on stderr
            exit_code = 1
            state.error = state.error or f"{type(exc).__name__}: {exc}".splitlines()[0]
            raise
        finally:
            _script = previous
            if console_quiet is not None:
                err.console.quiet = console_quiet
            if script_json:
                stdout.write(_json_object(name, exit_code, error=state.error, messages=state.messages,
                                          output=captured.getvalue(), fields=state.fields) + "\n")
                stdout.flush()

    params = [p for p in signature.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    command.__signature__ = signature.replace(parameters=params + extra)
    command.__annotations__ = {**getattr(function, "__annotations__", {}),
                               **{p.name: p.annotation for p in extra}}
    command.script_options = True
    return command


def _add_script_options(typer_app: typer.Typer) -> None:
    """Give every command of `typer_app` and of its sub-apps ``--json`` and ``--quiet`` (once)."""
    for info in typer_app.registered_commands:
        if info.callback is not None and not getattr(info.callback, "script_options", False):
            info.callback = _with_script_options(info.callback)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _add_script_options(group.typer_instance)


def user_errors(function):
    """Turn FaceRegError into one line on stderr and its exit status (2, or 3 for an untrusted result).

    Also one line, exit 2: a non-finite float option, too little memory, a full disk or a permission
    problem. Other exceptions are bugs and keep their traceback.
    """

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        try:
            _check_finite_options(kwargs)
            return function(*args, **kwargs)
        except FaceRegError as exc:
            _say(f"error: {exc}")
            raise typer.Exit(code=exc.exit_code) from None
        except MemoryError:
            _say("error: not enough memory for this input with these options; use smaller values "
                 "(image --size, --levels, durations, --workers) or a smaller input")
            raise typer.Exit(code=2) from None
        except OSError as exc:
            if exc.errno not in _USER_ERRNOS:
                raise
            where = exc.filename or "output"
            _say(f"error: {where}: {exc.strerror or exc}; check free space and permissions, or choose "
                 "another path")
            raise typer.Exit(code=2) from None

    return wrapper


def _check_finite_options(values: dict) -> None:
    """NaN and infinity are never meaningful option values (click's ranges let NaN through)."""
    ctx = get_current_context(silent=True)
    params = {p.name: p for p in ctx.command.params} if ctx is not None else {}
    for name, value in values.items():
        if isinstance(value, float) and not math.isfinite(value):
            param = params.get(name)
            flag = max(param.opts, key=len) if param is not None and param.opts else f"--{name.replace('_', '-')}"
            raise FaceRegError(f"{flag}: must be a finite number, got {value}")


def _memory_budget() -> int:
    """Bytes one command may plan to allocate: a quarter of the physical memory (at most 16 GiB)."""
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    return min(total // 4, 16 << 30)


def _check_memory(what: str, nbytes: float, hint: str) -> None:
    budget = _memory_budget()
    if nbytes > budget:
        raise FaceRegError(f"{what} would need about {nbytes / 2**30:.1f} GiB (this machine allows "
                           f"{budget / 2**30:.1f} GiB); {hint}")


def _blas_single_threaded() -> None:
    """One OpenBLAS thread for a command whose products are small (``landmark``: 6 x 6 to 7 x 2000):
    on two cores, waking OpenBLAS's second thread for each of them cost more than it saved, ~0.25 s
    CPU of a 90k-vertex scan's ~2.2 s, and on a busy machine each product waits for that thread's
    core (the results are the same: measured byte-identical landmark files). OpenBLAS reads the
    variable when numpy loads it, so this only acts before that; the user's own setting wins."""
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _check_suffix(path: Path, allowed: tuple[str, ...], what: str) -> None:
    if path.suffix.lower() not in allowed:
        raise FaceRegError(f"unsupported {what} {path.suffix or '(no extension)'!r}; use "
                           f"{', '.join(allowed[:-1])} or {allowed[-1]}" if len(allowed) > 1 else
                           f"unsupported {what} {path.suffix or '(no extension)'!r}; use {allowed[0]}", path=path)


#: Extensions of files the commands write or read: a folder output named like this is a mistake.
_FILE_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".png", ".jpg", ".gif", ".mp4", ".json", ".npz",
                  ".fap", ".mtl")


def _claim(path: Path, command: str, *, inputs=(), datasets=(), folder: bool = False, overwrite: bool = False):
    from facereg.io.outputs import claim_output

    return claim_output(path, command=command, inputs=inputs, datasets=datasets, folder=folder,
                        overwrite=overwrite)


def _staged(target):
    from facereg.io.outputs import staged_output

    return staged_output(target)


FrameOption = Annotated[str, typer.Option("--frame", help="Frame of a .glb output: head (y up, looking +z, "
                                          "origin between the eyes) or scan (the scan's own frame).")]
MouthOption = Annotated[bool, typer.Option("--mouth/--no-mouth", help="Attach the inner-mouth surface (a "
                                          "shaded mouth bag on the inner lip contour) to a registered face.")]
OverwriteOption = Annotated[bool, typer.Option("--overwrite", help="Replace an existing output that this "
                                               "command did not write (never an input or another kind of folder).")]


def _version(value: bool) -> None:
    if value:
        out.print(f"facereg {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def main(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                               help="Print the version and exit.")] = False) -> None:
    """facereg: landmark, register and animate raw textured 3D face scans."""


@app.command(rich_help_panel="1. Scans")
@user_errors
def info(mesh: Annotated[Path, typer.Argument(help="Mesh file (.obj, .ply, .stl, .glb).")],
         unit: UnitOption = None) -> None:
    """Counts, bounding box and guessed unit, colour source, borders, components, degenerate faces."""
    from facereg.io import load_mesh
    from facereg.io.obj import obj_texture_size
    from facereg.mesh import format_mesh_report, mesh_report

    # An OBJ's texture: only the image's header is read (its size is all that is printed).
    header_only = mesh.suffix.lower() == ".obj"
    scan = load_mesh(mesh, unit=unit, load_texture=not header_only)
    report = mesh_report(scan, texture_size=obj_texture_size(mesh) if header_only and scan.uv is not None
                         else None)
    report_fields(mesh=str(mesh), report=report._asdict())
    out.print(format_mesh_report(report, path=mesh, unit_given=bool(unit)), highlight=False, markup=False)


@data_app.command("sample")
@user_errors
def data_sample(force: Annotated[bool, typer.Option(help="Fetch again even if cached.")] = False) -> None:
    """Make the menpo3d sample (james scan + template, with landmarks) available in the cache."""
    from facereg.datasets.sample import fetch_sample

    folder = fetch_sample(force=force)
    out.print(str(folder), highlight=False)



@data_app.command("synth")
@user_errors
def data_synth(
        out_dir: Annotated[Path, typer.Option("--out", help="New or empty folder (or an earlier synthetic dataset).")],
        subjects: Annotated[int, typer.Option(min=1, max=1000, help="Number of people (s00, s01, ...).")] = 30,
        seed: Annotated[int, typer.Option(min=0, max=2**63 - 1, help="Random seed; the same seed gives the same bytes.")] = 0,
        width: Annotated[int, typer.Option(min=16, max=4000, help="Range image width in pixels.")] = 300,
        height: Annotated[int, typer.Option(min=16, max=4000, help="Range image height in pixels (300x360: ~55k vertices).")] = 360,
        noise: Annotated[float, typer.Option(min=0.0, max=10.0, help="Depth noise along each ray, standard deviation in mm.")] = 0.1,
        holes: Annotated[float, typer.Option(min=0.0, max=100.0, help="Mean number of random holes per scan.")] = 2.0,
        expressions: Annotated[Optional[str], typer.Option(
            help="Comma-separated subset of neutral,joy,sadness,surprise,anger,disgust,fear.")] = None,
        texture_scale: Annotated[int, typer.Option(min=1, max=8, help="Photo resolution as a multiple of the range image.")] = 2,
        workers: Annotated[int, typer.Option(min=1, max=64, help="Worker processes.")] = 2,
        progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
        framing: Annotated[str, typer.Option(help="Comma-separated framings mixed over the scans: face, head "
                                             "(scalp, hair, ears, neck), shoulders, profile (45-70 deg yaw).")]
        = "face,head,shoulders,profile",
        untextured_share: Annotated[float, typer.Option(min=0.0, max=1.0, help="Share of scans written geometry-only.")] = 0.25,
        pose: Annotated[str, typer.Option(help="Pose ranges: wide (yaw +-35, pitch/roll +-17.5 deg) or narrow "
                                          "(+-20/10/6: the paper-like database with --framing face "
                                          "--untextured-share 0).")] = "wide",
        overwrite: OverwriteOption = False) -> None:
    """Synthesize raw textured scans of ICT-FaceKit people with exact ground truth (virtual scanner)."""
    from facereg.datasets.synth import EXPRESSIONS, POSE_RANGES, synthesize_dataset
    from facereg.errors import DatasetError

    chosen = tuple(e.strip() for e in expressions.split(",") if e.strip()) if expressions else EXPRESSIONS
    if pose not in POSE_RANGES:
        raise DatasetError(f"--pose must be one of {', '.join(POSE_RANGES)}, got {pose!r}")
    # Per worker: the photo (3 bytes/px) and the range image's arrays (~200 bytes/px).
    pixels = width * height
    _check_memory("--width x --height x --texture-scale", workers * pixels * (3 * texture_scale ** 2 + 200),
                  "use smaller --width/--height/--texture-scale or fewer --workers")
    manifest = synthesize_dataset(out_dir, subjects=subjects, seed=seed, width=width, height=height,
                                  noise_mm=noise, holes=holes, expressions=chosen, texture_scale=texture_scale,
                                  workers=workers, progress=progress, overwrite=overwrite,
                                  framings=tuple(f.strip() for f in framing.split(",") if f.strip()),
                                  untextured_share=untextured_share, **POSE_RANGES[pose])
    out.print(str(manifest), highlight=False)


def _fetch_command(name: str, from_path: Optional[Path], mirror: Optional[str], force: bool) -> None:
    from facereg.datasets.fetch import fetch_data

    from rich.progress import DownloadColumn, Progress, TransferSpeedColumn

    with Progress(*Progress.get_default_columns(), DownloadColumn(), TransferSpeedColumn(), console=err.console,
                  transient=True, disable=not err.console.is_terminal) as bar:
        task = bar.add_task(f"Fetching {name}", total=None)
        folder = fetch_data(name, from_path=from_path, mirror=mirror, force=force,
                            progress=lambda done, total: bar.update(task, completed=done, total=total))
    report_fields(folder=str(folder))
    out.print(str(folder), highlight=False)


FetchFromOption = Annotated[Optional[Path], typer.Option("--from", help="Copy the files from this folder "
                                                         "instead of downloading (same layout; checked).")]
FetchMirrorOption = Annotated[Optional[str], typer.Option("--mirror", help="Base URL serving the files in the "
                                                          "cache's layout, instead of the upstream URLs.")]
FetchForceOption = Annotated[bool, typer.Option("--force", help="Fetch every file again.")]


@data_app.command("ict")
@user_errors
def data_ict(from_path: FetchFromOption = None, mirror: FetchMirrorOption = None,
             force: FetchForceOption = False) -> None:
    """Fetch the ICT-FaceKit face model (github.com/ICT-VGL/ICT-FaceKit, pinned commit, ~400 MB, MIT
    licence) into the cache; used when ../shared is absent. Resumable; every file checked (sha256)."""
    _fetch_command("ict", from_path, mirror, force)


@data_app.command("fap-samples")
@user_errors
def data_fap_samples(from_path: FetchFromOption = None, mirror: FetchMirrorOption = None,
                     force: FetchForceOption = False) -> None:
    """Fetch the real MPEG-4 .fap samples (Xface, VREng, Greta; pinned commits) into the cache; used
    when ../shared is absent. Resumable; every file checked (sha256)."""
    _fetch_command("fap-samples", from_path, mirror, force)


# --- commands of later pipeline stages are added below ---------------------------------------------

ict_app = typer.Typer(no_args_is_help=True, help="The ICT-FaceKit face model (facereg.models.ict).")
IctSourceOption = Annotated[Optional[Path], typer.Option("--source", help="FaceXModel.tar.xz or an "
                                                         "ICT-FaceKit clone (default: ../shared).")]


@ict_app.command("info")
@user_errors
def ict_info(source: IctSourceOption = None) -> None:
    """Load the ICT model (building its cache on first use) and print its sizes."""
    from facereg.models.ict import PART_VERTEX_RANGES, load_ict

    model = load_ict(source)
    out.print(f"{model.vertex_count} vertices, {len(model.faces)} triangles, {model.identity_count} "
              f"identity modes, {model.expression_count} expressions\nparts: "
              f"{', '.join(PART_VERTEX_RANGES)}", highlight=False, markup=False)


@ict_app.command("instance")
@user_errors
def ict_instance(out_path: Annotated[Path, typer.Argument(metavar="OUT", help="Output mesh (.obj, .ply, .glb).")],
                 source: IctSourceOption = None,
                 seed: Annotated[Optional[int], typer.Option(min=0, max=2**63 - 1, help="Random N(0,1) identity from this seed; "
                                                                  "the generic neutral if unset.")] = None,
                 expression: Annotated[Optional[list[str]], typer.Option(
                     help="NAME=WEIGHT with an ARKit shape name; repeatable.")] = None,
                 parts: Annotated[Optional[str], typer.Option(help="Comma-separated parts or groups "
                                                                   "(e.g. scan = skin + eyeballs).")] = None,
                 overwrite: OverwriteOption = False) -> None:
    """Write one ICT model instance (mm, UVs kept)."""
    from facereg.io import save_mesh
    from facereg.models.ict import load_ict

    _check_suffix(out_path, (".obj", ".ply", ".glb"), "output")
    target = _claim(out_path, "ict instance", inputs=[source], overwrite=overwrite)
    weights = {}
    for item in expression or []:   # the weights before any work; the names need the model
        name, _, value = item.partition("=")
        try:
            weights[name] = float(value)
        except ValueError:
            weights[name] = None
        if weights[name] is None or not (math.isfinite(weights[name]) and abs(weights[name]) <= 10):
            raise FaceRegError(f"bad --expression {item!r}; use NAME=WEIGHT with WEIGHT a number in [-10, 10]")
    model = load_ict(source)
    for item in expression or []:
        if item.partition("=")[0] not in model.expression_names:
            raise FaceRegError(f"bad --expression {item!r}; use NAME=WEIGHT with NAME one of "
                               f"{', '.join(model.expression_names)}")
    part_list = parts.split(",") if parts else None
    if part_list:
        try:
            model.part_names(part_list)
        except ValueError as exc:
            raise FaceRegError(str(exc)) from None
    identity = None if seed is None else model.random_identity_weights(seed)
    mesh = model.instance_mesh(identity, weights, parts=part_list)
    with _staged(target) as staged:
        save_mesh(staged, mesh)
    out.print(str(out_path), highlight=False)


@app.command(rich_help_panel="1. Scans")
@user_errors
def render(input_path: Annotated[Path, typer.Argument(metavar="INPUT", help="Mesh (.obj, .ply, .stl, .glb). "
                                                      "An animated .glb renders its animation.")],
           output: Annotated[Path, typer.Option("-o", "--output", help="Output .png (still) or .gif/.mp4 "
                                                "(turntable, or the animation of an animated .glb).")],
           yaw: Annotated[float, typer.Option(min=-360.0, max=360.0, help="Camera yaw, degrees; + moves the camera toward +x.")] = 0.0,
           pitch: Annotated[float, typer.Option(min=-90.0, max=90.0, help="Camera pitch, degrees; + looks down from above.")] = 0.0,
           size: Annotated[int, typer.Option(min=16, max=8192, help="Image width and height, pixels.")] = 512,
           frames: Annotated[int, typer.Option(min=1, max=3600, help="Turntable frames for .gif/.mp4.")] = 36,
           fps: Annotated[float, typer.Option(min=0.1, max=240.0, help="Video frames per second.")] = 24.0,
           turntable_video: Annotated[bool, typer.Option("--turntable/--no-turntable",
                                                         help="For an animated .glb: a turntable instead of its animation.")] = False,
           antialias: Annotated[int, typer.Option(min=1, max=8, help="Supersampling factor per axis.")] = 2,
           time: Annotated[Optional[float], typer.Option("--time", min=0.0, max=1e6, help="Animated .glb: "
                           "the pose this many seconds into its animation.")] = None,
           frame: Annotated[Optional[int], typer.Option("--frame", min=0, max=10**7, help="Animated .glb: "
                            "the pose of this keyframe (from 0).")] = None,
           weights: Annotated[Optional[str], typer.Option("--weights", help="A .glb with morph targets: "
                              "the pose of these weights, joy=1,surprise=0.5 or one value per target.")] = None,
           unit: UnitOption = None,
           overwrite: OverwriteOption = False) -> None:
    """Render a mesh with the CPU renderer: a still, a turntable video, or a GLB's morph animation.

    --time, --frame or --weights pose an animated GLB: a .png shows that pose (else the rest pose),
    a .gif/.mp4 a turntable of it."""
    _check_suffix(output, (".png", ".gif", ".mp4"), "output")
    # The rasteriser keeps ~64 bytes per supersampled pixel; a video keeps its frames (3 bytes/px).
    video_frames = 0 if output.suffix.lower() == ".png" else frames
    _check_memory(f"--size {size} with --antialias {antialias}", (size * antialias) ** 2 * 64 +
                  video_frames * size * size * 3, "use a smaller --size, --antialias or fewer --frames")
    target = _claim(output, "render", inputs=[input_path], overwrite=overwrite)
    from facereg.export.preview import render_file

    with _staged(target) as staged:
        render_file(input_path, staged, yaw_deg=yaw, pitch_deg=pitch, size=size, frame_count=frames, fps=fps,
                    turntable_video=turntable_video, antialias=antialias, unit=unit, time_s=time,
                    frame=frame, weights=weights, console=err.console)
    err.print(f"wrote {output}", highlight=False)


@mpeg4_app.command("info")
@user_errors
def mpeg4_info(fap_file: Annotated[Path, typer.Argument(metavar="FILE.fap", help="ASCII MPEG-4 .fap file.")]) -> None:
    """Summarise a .fap file: header, frames, and the range of each FAP it sends."""
    from facereg.mpeg4.describe import describe_fap_file

    out.print(describe_fap_file(fap_file), highlight=False, markup=False)


@mpeg4_app.command("fap-visemes")
@user_errors
def mpeg4_fap_visemes(
        phonemes: Annotated[str, typer.Argument(help='Phonemes, e.g. "HH AH0 L OW1" or "p:0.08 A::0.25 sil".')],
        out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .fap file.")],
        fps: Annotated[float, typer.Option(min=1.0, max=240.0, help="Frames per second.")] = 25.0,
        phoneme_duration: Annotated[float, typer.Option(min=0.01, max=10.0, help="Seconds per phoneme without its own.")] = 0.1,
        transition: Annotated[float, typer.Option(min=0.0, max=10.0, help="Cross-fade between visemes, seconds.")] = 0.06,
        alphabet: Annotated[str, typer.Option(help="auto, sampa or arpabet.")] = "auto",
        expand: Annotated[bool, typer.Option(help="Write low-level FAPs instead of FAP 1.")] = False,
        overwrite: OverwriteOption = False) -> None:
    """Write a viseme track (FAP 1, or expanded low-level FAPs) for a phoneme string as a .fap file."""
    from facereg.io.fap import fap_stream_from_amplitudes, write_fap
    from facereg.mpeg4.recipes import expand_high_level, phonemes_to_fap_stream

    if alphabet not in ("auto", "sampa", "arpabet"):
        raise FaceRegError(f"unknown --alphabet {alphabet!r}; use auto, sampa or arpabet")
    _check_suffix(out_path, (".fap",), "output")
    target = _claim(out_path, "mpeg4 fap-visemes", overwrite=overwrite)
    stream = phonemes_to_fap_stream(phonemes, frame_rate=fps, phoneme_duration_s=phoneme_duration,
                                    transition_s=transition, alphabet=alphabet)
    if expand:
        stream = fap_stream_from_amplitudes(expand_high_level(stream), frame_rate=fps, name="visemes")
    with _staged(target) as staged:
        write_fap(staged, stream)
    err.print(f"wrote {out_path}: {stream.frame_count} frames at {fps:g} fps", highlight=False)


@app.command("landmark", rich_help_panel="2. Landmarks")
@user_errors
def landmark_cmd(input_mesh: Annotated[Path, typer.Argument(metavar="INPUT_MESH", help="Scan to landmark (.obj, .ply, .stl, .glb).")],
                 model: Annotated[Path, typer.Option("--model", help="The hand-landmarked model mesh.")],
                 model_landmarks: Annotated[Path, typer.Option("--model-landmarks", help="The model's landmarks (.json, .pp, .ljson).")],
                 out_path: Annotated[Path, typer.Option("-o", "--out", help="Output landmarks: .json (positions, "
                                                        "costs, confidence), .pp or .ljson (positions).")],
                 pinned: Annotated[Optional[Path], typer.Option("--pinned", help="Landmarks known on the input, kept "
                                                                "exactly; the rest are matched around them.")] = None,
                 unit: UnitOption = None,
                 model_unit: Annotated[Optional[str], typer.Option(help="Unit of the model mesh (guessed when omitted).")] = None,
                 lam: Annotated[float, typer.Option("--lam", min=0.0, max=1.0, help="Weight of appearance against "
                                                    "structure, E = lam d_A + (1 - lam) d_S.")] = 0.5,
                 lam_a: Annotated[float, typer.Option("--lam-a", min=0.0, max=1.0, help="Weight of colour against "
                                                      "curvature in d_A.")] = 0.5,
                 lam_s: Annotated[float, typer.Option("--lam-s", min=0.0, max=1.0, help="Weight of edge angle against "
                                                      "edge length in the structural cost.")] = 0.5,
                 appearance: Annotated[str, typer.Option(help="Colour compared as texture patches around the points "
                                                         "(patch) or at the points (point, the paper's).")] = "patch",
                 deform: Annotated[bool, typer.Option("--deform/--no-deform", help="Bend the model onto the input "
                                                      "before matching (off: similarity only, the paper's literal "
                                                      "pipeline).")] = True,
                 hint: Annotated[Optional[str], typer.Option("--hint", help="Start from three points on the input: "
                                                             "right inner eye corner, left inner eye corner, nose tip "
                                                             "(subject's sides), as 'x,y,z;x,y,z;x,y,z' in the input's "
                                                             "unit or a landmark file holding iBUG 39, 42, 30.")] = None,
                 detector: Annotated[str, typer.Option("--detector", help="Fuse the result with a 2-D face-landmark "
                                                       "detector run on renders of the scan: dlib (iBUG-68 points "
                                                       "calibrated on the model, so they keep the model's convention; "
                                                       "pip install 'facereg[detector]'; its model excludes "
                                                       "commercial use), dlib-ibug (towards the detector's own iBUG "
                                                       "300-W image convention), auto (dlib when installed) or "
                                                       "none.")] = "auto",
                 overwrite: OverwriteOption = False) -> None:
    """Find the model's landmarks on INPUT_MESH by structural graph matching (paper III.A)."""
    _blas_single_threaded()
    import numpy as np

    from facereg._imports import prime_scipy

    prime_scipy()

    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks_on, write_landmarks
    from facereg.landmarks.match import APPEARANCES, DETECTORS, HINT_NAMES, match_landmarks, require_plausible
    from facereg.landmarks.memo import load_model, save_model
    from facereg.units import MM_PER_UNIT

    if appearance not in APPEARANCES:
        raise FaceRegError(f"unknown --appearance {appearance!r}; use {' or '.join(APPEARANCES)}")
    if detector not in DETECTORS:
        raise FaceRegError(f"unknown --detector {detector!r}; use one of {', '.join(DETECTORS)}")
    if detector == "auto":   # decided before any work, said in the last line
        from facereg.landmarks.detect2d import resolve_detector

        detector = resolve_detector(detector)
        detector_note = "" if detector == "dlib" else " (auto: facereg[detector] is not installed)"
    else:
        detector_note = ""
    if detector in ("dlib", "dlib-ibug"):   # before any work: say what to install
        from facereg.landmarks.detect2d import require_detector

        require_detector(prefetch=True)   # loads in a child process while the matching runs
    _check_suffix(out_path, (".json", ".pp", ".ljson"), "output")
    hint_file = Path(hint) if hint is not None and Path(hint).suffix.lower() in (".json", ".pp", ".ljson") else None
    target = _claim(out_path, "landmark", inputs=[input_mesh, model, model_landmarks, pinned, hint_file],
                    overwrite=overwrite)
    model_mesh = load_model(model, unit=model_unit)   # from the model cache after the first run
    model_lm = read_landmarks_on(model_landmarks, model_mesh)
    scan = load_mesh(input_mesh, unit=unit)
    fixed = read_landmarks_on(pinned, scan) if pinned else None
    hint_points = None
    if hint is not None:
        if hint_file is not None:
            given = read_landmarks_on(hint_file, scan)
            if not all(n in given.names for n in HINT_NAMES):
                raise FaceRegError(f"{hint}: --hint needs the landmarks {', '.join(HINT_NAMES)} (iBUG 39, 42, 30)")
            hint_points = given.subset(HINT_NAMES).positions
        else:
            try:
                hint_points = np.array([[float(v) for v in p.split(",")] for p in hint.split(";")], dtype=np.float64)
            except ValueError:
                hint_points = None
            if hint_points is None or hint_points.shape != (3, 3):
                raise FaceRegError(f"--hint {hint!r}: give three points 'x,y,z;x,y,z;x,y,z' (right inner eye "
                                   "corner; left inner eye corner; nose tip) or a landmark file")
            hint_points = hint_points * MM_PER_UNIT[scan.source_unit]
    result = match_landmarks(model_mesh, model_lm, scan, pinned=fixed, lam=lam, lam_a=lam_a, lam_s=lam_s,
                             appearance=appearance, deform=deform, hint=hint_points, detector=detector)
    save_model(model_mesh)
    verdict = require_plausible(result, path=input_mesh).plausibility
    landmarks = result.landmarks
    landmarks = landmarks.__class__(landmarks.scheme, landmarks.names, landmarks.positions, landmarks.vertex_index,
                                    landmarks.pinned, {**landmarks.extras,
                                                       "fit_coverage": np.full(len(landmarks), verdict.coverage),
                                                       "fit_shape_distance": np.full(len(landmarks),
                                                                                     verdict.shape_distance)})
    with _staged(target) as staged:
        write_landmarks(staged, landmarks, unit="mm" if out_path.suffix.lower() == ".json" else scan.source_unit,
                        mesh_name=input_mesh.name)
    confidence = landmarks.extras["confidence"]
    hidden = int((~landmarks.extras["visible"].astype(bool)).sum())
    err.print(f"{out_path}: {len(confidence)} landmarks; {int((confidence < 0.1).sum())} with low confidence, "
              f"{hidden} not visible on the scan; fit: {verdict.coverage:.0%} of the model face on the scan, "
              f"shape distance {verdict.shape_distance:.2f} (check them with `facereg correct`)",
              highlight=False)
    if detector == "none":
        err.print(f"2-D detector: none{detector_note}", highlight=False)
    else:
        fused = int(np.asarray(landmarks.extras["detector_found"]).sum())
        how = "towards its iBUG 300-W convention" if detector == "dlib-ibug" else "calibrated on the model"
        err.print(f"2-D detector: {detector} ({how}), {fused} landmarks fused", highlight=False)


@app.command("correct", rich_help_panel="2. Landmarks")
@user_errors
def correct_cmd(input_mesh: Annotated[Optional[Path], typer.Argument(metavar="INPUT_MESH", help="The scan whose landmarks to correct.")] = None,
                landmarks_path: Annotated[Optional[Path], typer.Argument(metavar="LANDMARKS", help="Its landmarks (.json, .pp, .ljson), "
                                                                         "e.g. the output of `facereg landmark`.")] = None,
                out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Where Save writes (default: "
                                                                 "LANDMARKS itself is never overwritten: STEM.corrected.json).")] = None,
                model: Annotated[Optional[Path], typer.Option(help="Model mesh, to re-run the matching around pinned landmarks.")] = None,
                model_landmarks: Annotated[Optional[Path], typer.Option(help="The model's landmarks.")] = None,
                batch: Annotated[Optional[Path], typer.Option(help="Review a folder instead: every scan with a landmark "
                                                              "file beside it, worst first; Save and next writes "
                                                              "STEM.corrected.json beside each. A `facereg batch` "
                                                              "output: its scans worst first, and its next run uses "
                                                              "the corrections.")] = None,
                preview: Annotated[Optional[Path], typer.Option(help="A registered mesh with morph targets (.glb, e.g. from "
                                                                "`facereg export`) to show beside the scan, a weight slider per target.")] = None,
                port: Annotated[int, typer.Option(min=0, max=65535, help="Port on 127.0.0.1 (0 = any free port).")] = 0,
                open_browser: Annotated[bool, typer.Option("--browser/--no-browser", help="Open the page in a browser.")] = True,
                unit: UnitOption = None) -> None:
    """Inspect matched landmarks in 3D in the browser, re-mark wrong ones, re-run the matching with them pinned."""
    import webbrowser

    from facereg.viewer.server import serve
    from facereg.viewer.session import open_session
    from facereg.viewer.terminal import serve_until_quit

    queue = None
    if batch is not None:
        from facereg.viewer.batch import Batch, find_batch_items

        if input_mesh is not None or out_path is not None or preview is not None:
            raise FaceRegError("--batch reviews a folder: give no INPUT_MESH, LANDMARKS, -o or --preview with it")
        items = find_batch_items(batch)
        queue = Batch(items, lambda item: open_session(item.mesh_path, item.landmarks_path, out_path=item.out_path,
                                                       model_path=model, model_landmarks_path=model_landmarks,
                                                       unit=unit or item.unit))
        session = queue.first()
    elif input_mesh is None or landmarks_path is None:
        raise FaceRegError("give INPUT_MESH and LANDMARKS (or --batch FOLDER)")
    else:
        session = open_session(input_mesh, landmarks_path, out_path=out_path, model_path=model,
                               model_landmarks_path=model_landmarks, unit=unit, preview_path=preview)
    server = serve(session, port=port, batch=queue)
    # The URL carries the session's secret token: only whoever sees this line can open the page.
    what = f"{len(queue.items)} scans, worst first" if queue is not None else f"Save writes {session.out_path}"
    err.print(f"correction tool at {server.url} (q or the page's Quit to stop); {what}", highlight=False,
              soft_wrap=True)
    if open_browser:
        webbrowser.open(server.url)
    serve_until_quit(server, say=lambda text: err.print(text, highlight=False, soft_wrap=True))


@app.command("mark", rich_help_panel="2. Landmarks")
@user_errors
def mark_cmd(input_mesh: Annotated[Path, typer.Argument(metavar="INPUT_MESH", help="The mesh to mark (e.g. the model).")],
             out_path: Annotated[Path, typer.Option("-o", "--out", help="Landmarks to write (.json, .pp, .ljson); "
                                                    "if it exists with the same names, marking continues from it.")],
             scheme: Annotated[Optional[str], typer.Option(help="Points to mark: ibug68 or facereg48.")] = None,
             names: Annotated[Optional[Path], typer.Option(help="Points to mark: a JSON list of names, or a "
                                                           "landmark file whose names are used.")] = None,
             port: Annotated[int, typer.Option(min=0, max=65535, help="Port on 127.0.0.1 (0 = any free port).")] = 0,
             open_browser: Annotated[bool, typer.Option("--browser/--no-browser", help="Open the page in a browser.")] = True,
             unit: UnitOption = None) -> None:
    """Mark landmarks on a mesh from scratch in the browser, one after the other, in the template's order."""
    import webbrowser

    from facereg.viewer.server import serve
    from facereg.viewer.session import open_mark_session
    from facereg.viewer.terminal import serve_until_quit

    session = open_mark_session(input_mesh, out_path, scheme=scheme, names_path=names, unit=unit)
    server = serve(session, port=port)
    err.print(f"marking tool at {server.url} (q or the page's Quit to stop); Save writes {session.out_path}",
              highlight=False, soft_wrap=True)
    if open_browser:
        webbrowser.open(server.url)
    serve_until_quit(server, say=lambda text: err.print(text, highlight=False, soft_wrap=True))


landmarks_app = typer.Typer(no_args_is_help=True, help="Landmark files: convert between .json, .pp and .ljson.")


@landmarks_app.command("convert")
@user_errors
def landmarks_convert_cmd(in_path: Annotated[Path, typer.Argument(metavar="IN", help="Landmarks (.json, .pp, .ljson).")],
                          out_path: Annotated[Path, typer.Argument(metavar="OUT", help="Landmarks to write; the "
                                                                   "format follows the extension.")],
                          unit: Annotated[Optional[str], typer.Option("--unit", help="Unit of IN's positions when "
                                                                      ".pp/.ljson (guessed from their spread when "
                                                                      "omitted).")] = None,
                          out_unit: Annotated[str, typer.Option(help="Unit to write OUT's positions in (JSON "
                                                                "records it; .pp/.ljson should match their "
                                                                "mesh).")] = "mm",
                          overwrite: OverwriteOption = False) -> None:
    """Convert a landmark file between facereg JSON, MeshLab PickPoints (.pp) and menpo LJSON."""
    from facereg.io.landmarks import read_landmarks, write_landmarks
    from facereg.viewer.outputs import check_output_path

    check_output_path(out_path, {"IN": in_path}, option="OUT")   # a landmark name in an existing folder
    target = _claim(out_path, "landmarks convert", inputs=[in_path], overwrite=overwrite)
    landmarks = read_landmarks(in_path, unit=unit)
    with _staged(target) as staged:
        write_landmarks(staged, landmarks, unit=out_unit)
    err.print(f"{out_path}: {len(landmarks)} landmarks ({landmarks.scheme})", highlight=False)


#: Subdivision levels accepted: level 6 already gives ~35k vertices on the iBUG-68 base (4x per level).
MAX_LEVELS = 6


def _base_file(base: Optional[str]) -> Optional[Path]:
    return Path(base) if base and Path(base).suffix else None


@app.command("register", rich_help_panel="3. Registration")
@user_errors
def register_cmd(input_mesh: Annotated[Path, typer.Argument(metavar="INPUT_MESH", help="Raw scan (.obj, .ply, ...).")],
                 landmarks_path: Annotated[Path, typer.Argument(metavar="LANDMARKS", help="Landmarks (.json, .pp, .ljson).")],
                 out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .obj in the shared topology "
                                                        "(+ .mtl/.png and a .reg.npz sidecar of vertex flags).")],
                 levels: Annotated[int, typer.Option(min=0, max=MAX_LEVELS, help="Subdivision levels (each splits every triangle in 4).")] = 4,
                 base: Annotated[Optional[str], typer.Option(help="Base model: ibug68, facereg48 or a base JSON "
                                                             "(default: by the landmarks' scheme).")] = None,
                 unit: UnitOption = None,
                 overwrite: OverwriteOption = False) -> None:
    """Register a scan into the shared topology: base triangulation, subdivision, projection (paper III.B)."""
    _check_suffix(out_path, (".obj", ".ply", ".glb"), "output")
    target = _claim(out_path, "register", inputs=[input_mesh, landmarks_path, _base_file(base)], overwrite=overwrite)
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks_on
    from facereg.registration import register as register_scan
    from facereg.registration.dataset import save_registration

    mesh = load_mesh(input_mesh, unit=unit)
    landmarks = read_landmarks_on(landmarks_path, mesh)
    registration = register_scan(mesh, landmarks, base=base, levels=levels)
    with _staged(target) as staged:
        save_registration(staged, registration, mesh)
    counts = registration.status_counts()
    report_fields(out=str(out_path), vertex_count=int(registration.vertex_count), coverage=float(registration.coverage),
           fold_count=int(registration.fold_count), flags=counts)
    err.print(f"{out_path}: {registration.vertex_count} vertices, coverage {registration.coverage:.1%}, "
              f"{registration.fold_count} fold-overs, flags {counts}", highlight=False)


@app.command("register-dataset", rich_help_panel="3. Registration")
@user_errors
def register_dataset_cmd(dataset: Annotated[Path, typer.Argument(help="Scan folder (facereg data synth layout, "
                                                                  "or any folder `facereg batch` reads).")],
                         out_dir: Annotated[Path, typer.Option("--out", help="Registered dataset folder to write.")],
                         landmarks: Annotated[str, typer.Option(help="truth (the landmark files) or auto "
                                                                "(structural matching from the first neutral).")] = "truth",
                         levels: Annotated[int, typer.Option(min=0, max=MAX_LEVELS, help="Subdivision levels.")] = 4,
                         base: Annotated[str, typer.Option(help="ibug68, facereg48 or a base JSON.")] = "ibug68",
                         workers: Annotated[int, typer.Option(min=1, max=64, help="Worker processes.")] = 2,
                         write_obj: Annotated[bool, typer.Option(help="Also write a textured OBJ per scan.")] = True,
                         overwrite: OverwriteOption = False) -> None:
    """The same as `facereg batch DATASET --out DIR --landmarks given|auto` (kept for old scripts)."""
    if landmarks not in ("truth", "auto"):
        raise FaceRegError(f"unknown --landmarks {landmarks!r}; use truth or auto")
    _run_batch_command(dataset, out_dir, landmarks="given" if landmarks == "truth" else "auto", levels=levels,
                       base=base, write_obj=write_obj, workers=workers, overwrite=overwrite)


def _check_frame(frame: str) -> None:
    from facereg.export.frame import check_frame

    check_frame(frame)


def _dataset_base_name(dataset: Path) -> str:
    from facereg.registration.dataset import open_registered

    return open_registered(dataset).topology.base_name


def _glb_or_folder(out_path: Path, *, stem: str) -> bool:
    """True for a .glb output, False for a folder (no suffix); any other suffix is a user error."""
    if out_path.suffix.lower() == ".glb":
        return True
    if out_path.suffix:
        raise FaceRegError(f"unsupported output {out_path.suffix!r}; give {stem}.glb or a folder", path=out_path)
    return False


def _in_head_frame(glb_arguments: dict, frame: str, base_name: Optional[str], *, what=None,
                   mouth: bool = True) -> dict:
    """:func:`facereg.export.frame.glb_in_head_frame`, its note said on stderr."""
    from facereg.export.frame import glb_in_head_frame

    return glb_in_head_frame(glb_arguments, frame, base_name, what=what, mouth=mouth, note=_say)


@app.command("batch", rich_help_panel="3. Registration")
@user_errors
def batch_cmd(input_dir: Annotated[Path, typer.Argument(metavar="INPUT_DIR", help="Scans: one subfolder per person "
                                                        "(<person>/<expression>.obj|.ply|...), flat with --pattern, "
                                                        "or a CSV manifest.")],
              out_dir: Annotated[Path, typer.Option("--out", help="Output folder (outside INPUT_DIR); an earlier "
                                                    "batch output there is resumed.")],
              pattern: Annotated[Optional[str], typer.Option(help="Flat-folder file names, e.g. "
                                                             "'{person}_{expression}.obj'.")] = None,
              unit: Annotated[Optional[str], typer.Option("--unit", help="Unit of every scan: m, cm, mm or um "
                                                          "(guessed per scan when omitted).")] = None,
              model: Annotated[Optional[Path], typer.Option("--model", help="Hand-landmarked model scan: "
                                                            "landmarks for scans without a landmark file.")] = None,
              model_landmarks: Annotated[Optional[Path], typer.Option("--model-landmarks", help="The model's "
                                                                      "landmarks (.json, .pp, .ljson).")] = None,
              model_unit: Annotated[Optional[str], typer.Option(help="Unit of the model mesh (guessed when omitted).")] = None,
              levels: Annotated[int, typer.Option(min=0, max=MAX_LEVELS, help="Subdivision levels.")] = 4,
              base: Annotated[str, typer.Option(help="ibug68, facereg48 or a base JSON.")] = "ibug68",
              write_obj: Annotated[bool, typer.Option(help="Also write a textured OBJ per scan.")] = True,
              workers: Annotated[int, typer.Option(min=1, max=64, help="Worker processes of the local cluster.")] = 2,
              memory_limit: Annotated[float, typer.Option(min=0.25, max=1024.0, help="Memory limit per local "
                                                          "worker, GiB.")] = 2.0,
              scheduler: Annotated[Optional[str], typer.Option(help="Address of a running Dask scheduler "
                                                               "(tcp://host:8786) instead of a local cluster; "
                                                               "its workers must see the same files.")] = None,
              force: Annotated[bool, typer.Option("--force", help="Redo every scan, even unchanged ones.")] = False,
              landmarks: Annotated[str, typer.Option(help="given (each scan's landmark file; automatic for scans "
                                                     "without one) or auto (automatic for all but the model).")] = "given",
              animate: Annotated[bool, typer.Option("--animate", help="Also write <out>/<person>/animation.glb: "
                                                    "every registered expression from and back to neutral.")] = False,
              transfer_from: Annotated[Optional[str], typer.Option("--transfer-from", metavar="PERSON",
                                                                   help="Also write <out>/<person>/transfer_from_"
                                                                   "PERSON.glb: PERSON's expressions on each other "
                                                                   "person's neutral.")] = None,
              transfer_method: Annotated[str, typer.Option(help="Method of --transfer-from: plain, scaled or "
                                                           "deformation.")] = "plain",
              detector: Annotated[str, typer.Option("--detector", help="2-D face-landmark detector fused into the "
                                                     "automatic landmarks, as in `facereg landmark`: none (default "
                                                     "here), auto, dlib or dlib-ibug.")] = "none",
              overwrite: OverwriteOption = False) -> None:
    """Landmark and register a folder of scans (or a CSV manifest) on Dask: per-scan commits, resumable, a report.

    Automatic landmarks come from --model/--model-landmarks, by default from the first neutral scan
    with a landmark file. A CSV manifest has a header row and the columns scan (path relative to the
    CSV), and optionally person, expression, landmarks, unit. --animate and --transfer-from run per
    person once the scans are registered (head frame, mouth bag, as `facereg animate` / `transfer`),
    recorded in the manifest and the report, skipped on a re-run when unchanged."""
    _run_batch_command(input_dir, out_dir, pattern=pattern, unit=unit, model=model, model_landmarks=model_landmarks,
                       model_unit=model_unit, levels=levels, base=base, write_obj=write_obj, workers=workers,
                       memory_limit=f"{memory_limit}GiB", scheduler=scheduler, force=force, landmarks=landmarks,
                       animate=animate, transfer_from=transfer_from, transfer_method=transfer_method,
                       detector=detector, overwrite=overwrite)


def _count(number: int, noun: str) -> str:
    return f"{number} {noun}{'' if number == 1 else 's'}"


def _run_batch_command(input_dir: Path, out_dir: Path, *, workers: int = 2, scheduler: Optional[str] = None,
                       **options) -> None:
    """`facereg batch` (and its alias `register-dataset`): progress, one line per scan, the summary."""
    from facereg.datasets.batch import run_batch

    terminal = err.console.is_terminal
    bar_state = {}
    model_said = {}

    def started(to_do: int, skipped: int, model: Optional[str] = None) -> None:
        _say(f"{out_dir}: {to_do} scans to do, {skipped} unchanged and skipped"
             + ("" if scheduler else f", on {_count(min(workers, max(to_do, 1)), 'local worker')}"))
        if model and to_do:
            model_said["model"] = model
            _say(f"automatic landmarks from the model {model}")
        if terminal and to_do:
            from rich.progress import Progress

            bar_state["bar"] = Progress(console=err.console, transient=True)
            bar_state["bar"].start()
            bar_state["task"] = bar_state["bar"].add_task("Registering", total=to_do)

    def finished(record: dict, done: int, total: int) -> None:
        what = (f"coverage {record['coverage']:.1%}, {record['fold_count']} fold-overs" if record["status"] == "ok"
                else record.get("reason", ""))
        line = f"[{done}/{total}] {record['person']}/{record['expression']}: {record['status']} ({what})"
        if "bar" in bar_state:
            bar_state["bar"].update(bar_state["task"], completed=done)
            bar_state["bar"].console.print(line, highlight=False)
        else:
            _say(line)

    def stepped(record: dict, done: int, total: int) -> None:
        what = record["step"] + (f" from {record['source']}" if record["step"] == "transfer" else "")
        detail = record["output"] if record["status"] == "ok" else record.get("reason", "")
        _say(f"[{done}/{total}] {record['person']} {what}: {record['status']} ({detail})")

    try:
        result = run_batch(input_dir, out_dir, workers=workers, scheduler=scheduler, on_start=started,
                           on_record=finished, on_step=stepped, **options)
    finally:
        if "bar" in bar_state:
            bar_state["bar"].stop()
    bad = result.failed
    counts = {s: sum(r["status"] == s for r in result.records) for s in ("ok", "failed", "refused", "error")}
    report_fields(out=str(out_dir), scans=len(result.records), counts=counts, done=result.done, skipped=result.skipped,
           model=result.model, report=str(out_dir / "report.json"),
           failures=[{"scan": f"{r['person']}/{r['expression']}", "status": r["status"], "reason": r.get("reason")}
                     for r in bad],
           steps=[{k: r.get(k) for k in ("person", "step", "source", "status", "reason", "time_s", "output")}
                  for r in result.steps], steps_done=result.steps_done, steps_skipped=result.steps_skipped)
    _say(f"{out_dir}: {len(result.records) - len(bad)} of {len(result.records)} scans registered"
         + (f", {len(bad)} failed or refused (see {out_dir / 'report.html'})" if bad else "")
         + f"; report {out_dir / 'report.json'}")
    if result.steps:
        step_counts = {s: sum(r["status"] == s for r in result.steps) for s in ("ok", "failed", "skipped")}
        _say(f"{out_dir}: per-person steps: " + ", ".join(f"{v} {k}" for k, v in step_counts.items() if v)
             + (f" ({len(result.steps_skipped)} unchanged)" if result.steps_skipped else ""))


@app.command("animate", rich_help_panel="4. Animation")
@user_errors
def animate(person: Annotated[str, typer.Argument(help="Person (subject folder) in the registered dataset.")],
            out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .glb (morph targets + animation).")],
            dataset: Annotated[Path, typer.Option(help="Registered-dataset folder.")] = Path("registered"),
            sequence: Annotated[Optional[str], typer.Option(help="Comma-separated keyposes, e.g. "
                      "neutral,joy,neutral,surprise (default: every expression from and back to neutral).")] = None,
            fps: Annotated[float, typer.Option(min=1.0, max=240.0, help="Samples per second.")] = 30.0,
            hold: Annotated[float, typer.Option(min=0.0, max=600.0, help="Seconds each keypose is held.")] = 0.5,
            transition: Annotated[float, typer.Option(min=0.0, max=600.0, help="Seconds of each blend.")] = 0.5,
            ease: Annotated[str, typer.Option(help="linear or ease-in-out.")] = "linear",
            obj_sequence: Annotated[Optional[Path], typer.Option(help="Also write one OBJ per frame here.")] = None,
            frame: FrameOption = "head", mouth: MouthOption = True,
            overwrite: OverwriteOption = False) -> None:
    """Interpolate a person's registered expressions (paper fig. 9) into an animated GLB."""
    if ease not in ("linear", "ease-in-out"):
        raise FaceRegError(f"unknown --ease {ease!r}; use linear or ease-in-out")
    _check_suffix(out_path, (".glb",), "output")
    _check_frame(frame)
    if obj_sequence is not None and obj_sequence.suffix.lower() in _FILE_SUFFIXES:
        raise FaceRegError(f"--obj-sequence is a folder (one OBJ per frame), not a {obj_sequence.suffix} "
                           "file; give a folder name", path=obj_sequence)
    target = _claim(out_path, "animate", datasets=[dataset], overwrite=overwrite)
    frames_target = (_claim(obj_sequence, "animate --obj-sequence", datasets=[dataset], folder=True,
                            overwrite=overwrite) if obj_sequence is not None else None)
    from facereg.animation import animate_person
    from facereg.export import write_glb, write_obj_sequence
    from facereg.registration.dataset import open_registered

    registered = open_registered(dataset)
    keys = len(sequence.split(",")) if sequence else 2 * len(registered.expressions)
    samples = (keys * hold + keys * transition) * fps + keys
    _check_memory(f"--fps {fps:g} with --hold {hold:g} and --transition {transition:g}",
                  samples * int(registered.manifest.get("vertex_count", 0)) * 3 * 8 * (3 if obj_sequence else 1),
                  "use shorter --hold/--transition or a lower --fps")
    anim = animate_person(dataset, person, sequence=sequence.split(",") if sequence else None, fps=fps,
                          hold_s=hold, transition_s=transition, ease=ease)
    glb = _in_head_frame(anim.glb_arguments(), frame, registered.topology.base_name, mouth=mouth)
    with _staged(target) as staged:
        info = write_glb(staged, **glb)
    if frames_target is not None:
        with _staged(frames_target) as staged:
            write_obj_sequence(staged, anim.frames(), anim.faces, uv=anim.uv, face_uv=anim.face_uv,
                               texture=anim.texture)
    err.print(f"{out_path}: {len(info.target_names)} morph targets, {len(anim.times_s)} keyframes, "
              f"{anim.times_s[-1]:.1f} s", highlight=False)


class _MultiValueSource(typer.core.TyperCommand):
    """``--source A.obj B.obj ...`` (several files after one flag) as well as a repeated ``--source``:
    the words after a ``--source`` value, up to the next option, are more sources."""

    def parse_args(self, ctx, args):
        rewritten, after_source = [], False
        for word in args:
            if word == "--":
                after_source = False
            elif after_source and not word.startswith("-"):
                rewritten += ["--source", word]
                continue
            elif word.startswith("-"):
                after_source = word == "--source" or word.startswith("--source=")
                if word == "--source":
                    rewritten.append(word)
                    after_source = None   # the next word is the flag's own value
                    continue
            elif after_source is None:
                after_source = True
            rewritten.append(word)
        return super().parse_args(ctx, rewritten)


@app.command("transfer", rich_help_panel="4. Animation", cls=_MultiValueSource)
@user_errors
def transfer(out_path: Annotated[Path, typer.Option("-o", "--out", help="OUT.glb (one morph target per "
                                                    "expression) or a folder (one OBJ per expression).")],
             source: Annotated[Optional[list[Path]], typer.Option(help="Registered source expressions (.obj): "
                                                                  "--source A_joy.obj A_surprise.obj, or the flag repeated.")] = None,
             source_neutral: Annotated[Optional[Path], typer.Option(help="Registered source neutral (.obj).")] = None,
             target: Annotated[Optional[Path], typer.Option(help="Registered target neutral (.obj).")] = None,
             dataset: Annotated[Optional[Path], typer.Option(help="Registered-dataset folder (with --source-person/--target-person).")] = None,
             source_person: Annotated[Optional[str], typer.Option(help="Source person in --dataset.")] = None,
             target_person: Annotated[Optional[str], typer.Option(help="Target person in --dataset.")] = None,
             method: Annotated[str, typer.Option(help="plain, scaled or deformation.")] = "plain",
             smooth: Annotated[bool, typer.Option(help="Crease-aware smoothing of the transferred "
                                                  "displacements (--no-smooth: as solved).")] = True,
             unit: UnitOption = None,
             frame: FrameOption = "head", mouth: MouthOption = True,
             overwrite: OverwriteOption = False) -> None:
    """Apply one person's expressions to another registered neutral face (paper fig. 8)."""
    from facereg.animation import METHODS, transfer_expressions, transfer_person, write_expression_objs
    from facereg.export import write_glb

    if method not in METHODS:
        raise FaceRegError(f"unknown --method {method!r}; use one of {', '.join(METHODS)}")
    as_glb = _glb_or_folder(out_path, stem="OUT")
    _check_frame(frame)
    output = _claim(out_path, "transfer", inputs=[*(source or []), source_neutral, target],
                    datasets=[dataset], folder=not as_glb, overwrite=overwrite)
    if dataset is not None:
        if not (source_person and target_person):
            raise FaceRegError("--dataset needs --source-person and --target-person")
        anim = transfer_person(dataset, source_person, target_person, method=method, smooth=smooth)
        base_name = _dataset_base_name(dataset)
    else:
        if source_neutral is None or target is None or not source:
            raise FaceRegError("give --source-neutral, --source (repeatable) and --target, or --dataset")
        anim = transfer_expressions(source_neutral, source, target, method=method, unit=unit, smooth=smooth)
        from facereg.export.frame import registered_base_name

        base_name = registered_base_name(target)
    with _staged(output) as staged:
        if as_glb:
            write_glb(staged, **_in_head_frame(anim.glb_arguments(), frame, base_name, what=target,
                                               mouth=mouth))
        else:
            write_expression_objs(staged, anim)
    err.print(f"{out_path}: {', '.join(anim.target_names)} ({method})", highlight=False)


@app.command("caricature", rich_help_panel="4. Animation")
@user_errors
def caricature_cmd(out_path: Annotated[Path, typer.Option("-o", "--out", help="OUT.glb (morph from the mean "
                                                          "to the caricature) or .obj/.ply (static caricature).")],
                   dataset: Annotated[Path, typer.Option(help="Registered-dataset folder (its mean face).")],
                   person: Annotated[str, typer.Option(help="Person to caricature.")],
                   factor: Annotated[float, typer.Option(min=-10.0, max=10.0, help="0 = mean face, 1 = the person, >1 exaggerates.")] = 1.5,
                   scale: Annotated[bool, typer.Option(help="Similarity (size-free) mean instead of rigid.")] = False,
                   smooth: Annotated[bool, typer.Option(help="Exaggerate only the crease-aware smoothed "
                                                        "difference (--no-smooth: the raw one).")] = True,
                   frame: FrameOption = "head", mouth: MouthOption = True,
                   overwrite: OverwriteOption = False) -> None:
    """Exaggerate a person's difference from the dataset's mean face (paper fig. 10)."""
    _check_suffix(out_path, (".glb", ".obj", ".ply"), "output")
    _check_frame(frame)
    target = _claim(out_path, "caricature", datasets=[dataset], overwrite=overwrite)
    from facereg.animation import caricature
    from facereg.export import write_glb
    from facereg.io import save_mesh
    from facereg.mesh import FaceMesh

    result = caricature(dataset, person, factor=factor, allow_scale=scale, smooth=smooth)
    with _staged(target) as staged:
        if out_path.suffix.lower() == ".glb":
            write_glb(staged, **_in_head_frame(result.animation.glb_arguments(), frame,
                                                _dataset_base_name(dataset), mouth=mouth))
        else:
            a = result.animation
            save_mesh(staged, FaceMesh(result.vertices, a.faces, uv=a.uv, face_uv=a.face_uv, texture=a.texture))
    err.print(f"{out_path}: caricature of {person} x{factor} against the mean of {len(result.people)} people",
              highlight=False)


@evaluate_app.command("transfer")
@user_errors
def evaluate_transfer_cmd(dataset: Annotated[Path, typer.Argument(help="Registered-dataset folder.")],
                          pairs: Annotated[int, typer.Option(min=1, max=10000, help="Number of person pairs A -> B.")] = 6,
                          out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write the Markdown table here.")] = None,
                          overwrite: OverwriteOption = False) -> None:
    """Transfer every expression A -> B and compare with B's registered one (mean / p95 mm)."""
    target = _claim(out_path, "evaluate transfer", datasets=[dataset], overwrite=overwrite) if out_path else None
    from facereg.animation import evaluate_transfer
    from facereg.io.atomic import atomic_write_text

    table = evaluate_transfer(dataset, max_pairs=pairs).markdown()
    out.print(table, markup=False, highlight=False)
    if target is not None:
        with _staged(target) as staged:
            atomic_write_text(staged, table + "\n")


@evaluate_app.command("registration")
@user_errors
def evaluate_registration_cmd(dataset: Annotated[Path, typer.Argument(help="Scan folder with ground truth.")],
                              registered: Annotated[Path, typer.Option(help="Its registered dataset folder.")],
                              out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write the report (JSON) here.")] = None,
                              overwrite: OverwriteOption = False) -> None:
    """Correspondence error against the ground truth (per zone), surface distance, coverage, fold-overs."""
    import json

    target = (_claim(out_path, "evaluate registration", datasets=[dataset, registered], overwrite=overwrite)
              if out_path else None)
    from facereg.io.atomic import atomic_write_text
    from facereg.registration.evaluate import evaluate_registration, format_registration_report

    report = evaluate_registration(dataset, registered)
    out.print(format_registration_report(report), highlight=False, markup=False)
    if target is not None:
        with _staged(target) as staged:
            atomic_write_text(staged, json.dumps(report, indent=1, default=str) + "\n")


FaceOption = Annotated[Path, typer.Option("--face", help="Registered OBJ (landmark file or .reg.npz beside it), "
                                          "or any face mesh with STEM.landmarks.json/.ljson/.pp beside it.")]
LandmarksOption = Annotated[Optional[Path], typer.Option("--landmarks", help="iBUG-68 landmarks of --face.")]
AnimationOutOption = Annotated[Path, typer.Option("-o", "--out", help="Output .glb (morph targets + animation) "
                                                  "or .mp4/.gif (rendered).")]
SizeOption = Annotated[int, typer.Option(min=16, max=4096, help="Video frame size in pixels.")]


def _claim_mpeg4(path: Path, command: str, *, size: int, inputs, overwrite: bool, frame: str = "head"):
    from facereg.export.frame import check_frame

    _check_suffix(path, (".glb", ".mp4", ".gif"), "output")
    check_frame(frame)
    _check_memory(f"--size {size}", (2 * size) ** 2 * 64, "use a smaller --size")
    return _claim(path, command, inputs=inputs, overwrite=overwrite)


def _write_mpeg4(target, animation, *, size: int, frame: str = "head", mouth: bool = True) -> None:
    from facereg.export.animation import write_mpeg4_animation
    from facereg.render import rich_progress

    path = target.path
    frame_bytes = size * size * 3 if path.suffix.lower() != ".glb" else 0
    _check_memory(f"{animation.frame_count} frames at --size {size}", animation.frame_count * frame_bytes,
                  "use a shorter animation or a smaller --size")
    with rich_progress("Rendering", console=err.console) as progress, _staged(target) as staged:
        write_mpeg4_animation(staged, animation, size=size, progress=progress, frame=frame, mouth=mouth)
    note = f"; not on a surface face: FAPs {list(animation.unsupported)}" if animation.unsupported else ""
    err.print(f"wrote {path}: {animation.frame_count} frames, {len(animation.targets)} morph targets{note}",
              highlight=False)


@mpeg4_app.command("expression")
@user_errors
def mpeg4_expression_cmd(name: Annotated[str, typer.Argument(help="joy, sadness, anger, fear, disgust or surprise.")],
                         face: FaceOption, out_path: AnimationOutOption, landmarks: LandmarksOption = None,
                         intensity: Annotated[float, typer.Option(min=0.0, max=3.0, help="1 = the full recipe.")] = 1.0,
                         duration: Annotated[float, typer.Option(min=0.1, max=600.0, help="Seconds, neutral -> expression -> neutral.")] = 2.0,
                         size: SizeOption = 512, frame: FrameOption = "head", mouth: MouthOption = True,
                         overwrite: OverwriteOption = False) -> None:
    """Show an MPEG-4 expression (FAP 2 recipe) on a face (paper fig. 12-13)."""
    target = _claim_mpeg4(out_path, "mpeg4 expression", size=size, inputs=[face, landmarks],
                          overwrite=overwrite, frame=frame)
    from facereg.mpeg4.animate import mpeg4_expression
    from facereg.mpeg4.face import load_face

    _write_mpeg4(target, mpeg4_expression(load_face(face, landmarks_path=landmarks), name, intensity=intensity,
                                            duration_s=duration), size=size, frame=frame, mouth=mouth)


@mpeg4_app.command("visemes")
@user_errors
def mpeg4_visemes_cmd(phonemes: Annotated[str, typer.Argument(help='Phonemes, e.g. "h @ l @U" or "HH AH0 L OW1".')],
                      face: FaceOption, out_path: AnimationOutOption, landmarks: LandmarksOption = None,
                      fps: Annotated[float, typer.Option(min=1.0, max=240.0, help="Frames per second.")] = 25.0,
                      phoneme_duration: Annotated[float, typer.Option(min=0.01, max=10.0, help="Seconds per phoneme.")] = 0.12,
                      size: SizeOption = 512, frame: FrameOption = "head", mouth: MouthOption = True,
                      overwrite: OverwriteOption = False) -> None:
    """Speak a phoneme string with MPEG-4 visemes on a face."""
    target = _claim_mpeg4(out_path, "mpeg4 visemes", size=size, inputs=[face, landmarks],
                          overwrite=overwrite, frame=frame)
    from facereg.mpeg4.animate import mpeg4_visemes
    from facereg.mpeg4.face import load_face

    _write_mpeg4(target, mpeg4_visemes(phonemes, face=load_face(face, landmarks_path=landmarks), frame_rate=fps,
                                         phoneme_duration_s=phoneme_duration), size=size, frame=frame,
                 mouth=mouth)


@mpeg4_app.command("play")
@user_errors
def mpeg4_play_cmd(fap_file: Annotated[Path, typer.Argument(metavar="FILE.fap", help="ASCII MPEG-4 .fap stream.")],
                   face: FaceOption, out_path: AnimationOutOption, landmarks: LandmarksOption = None,
                   size: SizeOption = 512, frame: FrameOption = "head", mouth: MouthOption = True,
                   overwrite: OverwriteOption = False) -> None:
    """Play a real .fap stream on a face (GLB or video)."""
    target = _claim_mpeg4(out_path, "mpeg4 play", size=size, inputs=[fap_file, face, landmarks], 
                          overwrite=overwrite, frame=frame)
    from facereg.mpeg4.animate import mpeg4_play
    from facereg.mpeg4.face import load_face

    _write_mpeg4(target, mpeg4_play(fap_file, face=load_face(face, landmarks_path=landmarks)), size=size,
                 frame=frame, mouth=mouth)


@mpeg4_app.command("fit")
@user_errors
def mpeg4_fit_cmd(expression: Annotated[Path, typer.Argument(metavar="EXPRESSION_REGISTERED",
                                                             help="Registered expression scan (.obj).")],
                  neutral: Annotated[Path, typer.Option("--neutral", help="Registered neutral of the same person.")],
                  out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .fap file.")],
                  overwrite: OverwriteOption = False) -> None:
    """The FAP values that best reproduce a registered expression (least squares over the FAP basis)."""
    _check_suffix(out_path, (".fap",), "output")
    target = _claim(out_path, "mpeg4 fit", inputs=[expression, neutral], overwrite=overwrite)
    from facereg.mpeg4.animate import mpeg4_fit

    with _staged(target) as staged:
        fit = mpeg4_fit(expression, neutral=neutral, out=staged)
    err.print(f"wrote {out_path}: {int((abs(fit.values) >= 0.5).sum())} FAPs; RMS {fit.rms_mm:.2f} mm "
              f"(no motion {fit.baseline_rms_mm:.2f} mm)", highlight=False)


@evaluate_app.command("mpeg4")
@user_errors
def evaluate_mpeg4_cmd(dataset: Annotated[Optional[Path], typer.Argument(help="Registered dataset or synth "
                                                                        "database; omit for ICT instances.")] = None,
                       subjects: Annotated[Optional[int], typer.Option(min=1, max=1000, help="Only the first N subjects.")] = None,
                       out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write JSON here.")] = None,
                       overwrite: OverwriteOption = False) -> None:
    """Fit FAPs to every expression against its neutral: RMS / mean / p95 mm against no motion."""
    import json

    target = _claim(out_path, "evaluate mpeg4", datasets=[dataset], overwrite=overwrite) if out_path else None
    from facereg.io.atomic import atomic_write_text
    from facereg.mpeg4.evaluate import evaluate_mpeg4, format_table

    result = evaluate_mpeg4(dataset, subjects=subjects)
    out.print(format_table(result), markup=False, highlight=False)
    if target is not None:
        with _staged(target) as staged:
            atomic_write_text(staged, json.dumps(result, indent=1) + "\n")


@evaluate_app.command("landmarks")
@user_errors
def evaluate_landmarks_cmd(dataset: Annotated[Path, typer.Argument(help="Synthetic scan database folder.")],
                           out_dir: Annotated[Path, typer.Option("--out", help="Folder for landmarks.md/.json and the error pictures.")] = Path("eval"),
                           subjects: Annotated[Optional[int], typer.Option(min=1, max=1000, help="Use only the first N subjects.")] = None,
                           real_case: Annotated[bool, typer.Option("--real-case/--no-real-case", help="Also landmark "
                                                                   "james.obj from the menpo3d template and compare "
                                                                   "with james's own landmarks.")] = True,
                           overwrite: OverwriteOption = False) -> None:
    """The paper's protocols II and III (Tables II and III) on a synthetic database, beside the paper's numbers."""
    target = _claim(out_dir, "evaluate landmarks", datasets=[dataset], folder=True, overwrite=overwrite)
    with _staged(target) as staged:
        _evaluate_landmarks(dataset, staged, subjects=subjects, real_case=real_case, shown_dir=out_dir)


def _evaluate_landmarks(dataset: Path, out_dir: Path, *, subjects, real_case: bool, shown_dir: Path) -> None:
    from facereg.landmarks.evaluate import evaluate_landmarks, evaluate_real_case, markdown_table

    import numpy as np

    from facereg.datasets.synth import open_dataset
    from facereg.render import save_png
    from facereg.render.sheets import landmark_error_sheet

    table = evaluate_landmarks(dataset, out_dir=out_dir, subjects=subjects)
    out.print(markdown_table(table), markup=False, highlight=False)
    # The per-landmark errors drawn on the model person's face.
    subject, expression = table["reference"].split("/")
    database = open_dataset(dataset)
    face = database.mesh(subject, expression)
    points = database.landmarks(subject, expression).positions
    errors = {f"protocol {p}: mean error": np.array(e, dtype=float)
              for p, e in table["per_landmark_mean_error_mm"].items()}
    save_png(out_dir / "landmark_errors_on_face.png",
             landmark_error_sheet(face.vertices, face.faces, points, errors, uv=face.uv, face_uv=face.face_uv,
                                  texture=face.texture))
    if real_case:
        from facereg.datasets.sample import load_sample

        try:
            sample = load_sample()
        except FaceRegError as exc:   # the synthetic tables stand without it
            err.print(f"real case skipped: {exc}", markup=False, highlight=False)
            return
        report = evaluate_real_case(sample.template, sample.template_landmarks, sample.james,
                                    sample.james_landmarks, out_dir=out_dir)
        james = sample.james
        save_png(out_dir / "real_case_on_face.png",
                 landmark_error_sheet(james.vertices, james.faces, np.array(report["positions_mm"]),
                                      {"template -> james: error of each found landmark": report["per_landmark_error_mm"]},
                                      uv=james.uv, face_uv=james.face_uv, texture=james.texture))
        out.print(f"real case template -> james (james's own landmarks as truth): "
                  f"{report['mean_error_mm']:.2f} mm mean, {report['mismatch_pct']:.1f} % mismatch; "
                  f"51 inner points {report['inner51_mean_error_mm']:.2f} mm, "
                  f"{report['inner51_mismatch_pct']:.1f} %; jaw points {report['jaw_to_contour_mean_mm']:.2f} mm "
                  f"from the true contour ({shown_dir / 'real_case.json'})", markup=False, highlight=False)


# --- speech (issue 17 item 3): `facereg speak`, `facereg evaluate lipsync` ------------------------------------
SpeechFaceOption = Annotated[Path, typer.Option("--face", help="Registered OBJ (MPEG-4 visemes; landmarks or "
                                                ".reg.npz beside it) or an ARKit rig .glb (facereg rig).")]
VoiceOption = Annotated[str, typer.Option("--voice", help="espeak-ng voice (espeak-ng --voices): en, en-us, de, ...")]
RateOption = Annotated[int, typer.Option("--rate", min=80, max=450, help="Speaking rate, words per minute.")]
SpeechFpsOption = Annotated[float, typer.Option("--fps", min=1.0, max=240.0, help="Frames per second.")]


@app.command("speak", rich_help_panel="4. Animation")
@user_errors
def speak_cmd(text: Annotated[Optional[str], typer.Argument(metavar="TEXT", help="What to say (espeak-ng); "
                                                            "omit with --phonemes.")] = None,
              face: SpeechFaceOption = ..., out_path: Annotated[Path, typer.Option(
                  "-o", "--out", help="OUT.mp4 (video with the audio track) or OUT.glb (animation, OUT.wav "
                  "beside it).")] = ...,
              voice: VoiceOption = "en", rate: RateOption = 160,
              phonemes: Annotated[Optional[Path], typer.Option("--phonemes", help="Timed phonemes instead of "
                                                               "TEXT: Praat .TextGrid or aligner .csv/.tsv.")] = None,
              audio: Annotated[Optional[Path], typer.Option("--audio", help="The WAV the --phonemes were aligned to.")] = None,
              landmarks: LandmarksOption = None, fps: SpeechFpsOption = 25.0,
              intensity: Annotated[float, typer.Option(min=0.0, max=2.0, help="Scale of the mouth shapes.")] = 1.0,
              size: SizeOption = 512, frame: FrameOption = "head", overwrite: OverwriteOption = False) -> None:
    """Make a face speak: espeak-ng phonemes and audio (or timed phonemes and a WAV) -> visemes with
    coarticulation -> MP4 with sound, or GLB + WAV."""
    from facereg.export.frame import check_frame

    _check_suffix(out_path, (".mp4", ".glb"), "output")
    check_frame(frame)
    if text is not None and phonemes is not None:
        raise FaceRegError("give TEXT or --phonemes FILE --audio WAV, not both")
    if not face.is_file():
        raise FaceRegError("face not found; give a registered OBJ or a rig .glb", path=face)
    _check_memory(f"--size {size}", (2 * size) ** 2 * 64, "use a smaller --size")
    target = _claim(out_path, "speak", inputs=[face, landmarks, phonemes, audio], overwrite=overwrite)
    if out_path.suffix.lower() == ".glb":   # the WAV beside it is part of the output: never an input
        _claim(out_path.with_suffix(".wav"), "speak", inputs=[face, landmarks, phonemes, audio], overwrite=overwrite)
    from facereg.export.speech import load_speech, speech_for_face, write_speech
    from facereg.render import rich_progress

    speech = load_speech(text, voice=voice, rate_wpm=rate, phonemes_path=phonemes, audio_path=audio)
    result = speech_for_face(face, speech, frame_rate=fps, landmarks_path=landmarks, intensity=intensity)
    frames = result.animation.frame_count
    if out_path.suffix.lower() == ".mp4":
        _check_memory(f"{frames} frames at --size {size}", frames * size * size * 3,
                      "use a shorter text or a smaller --size")
    with rich_progress("Rendering", console=err.console) as progress, _staged(target) as staged:
        write_speech(staged, result, speech, size=size, progress=progress, frame=frame)
    extra = f" and {out_path.with_suffix('.wav')}" if out_path.suffix.lower() == ".glb" else ""
    err.print(f"wrote {out_path}{extra}: {speech.duration_s:.2f} s, {frames} frames at {fps:g} fps, "
              f"{len(speech.phonemes)} phonemes, {result.kind} mouth shapes", highlight=False)


@evaluate_app.command("lipsync")
@user_errors
def evaluate_lipsync_cmd(face: SpeechFaceOption,
                         text: Annotated[Optional[list[str]], typer.Option("--text", help="A sentence (repeat "
                                                                           "the option; default three).")] = None,
                         voice: VoiceOption = "en", rate: RateOption = 160, fps: SpeechFpsOption = 25.0,
                         landmarks: LandmarksOption = None,
                         out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write JSON here.")] = None,
                         overwrite: OverwriteOption = False) -> None:
    """Lip sync: mouth opening vs audio envelope (correlation) and viseme vs phoneme timing (ms)."""
    import json

    if not face.is_file():
        raise FaceRegError("face not found; give a registered OBJ or a rig .glb", path=face)
    target = _claim(out_path, "evaluate lipsync", inputs=[face, landmarks], overwrite=overwrite) if out_path else None
    from facereg.export.speech import SENTENCES, evaluate_lipsync
    from facereg.io.atomic import atomic_write_text

    report = evaluate_lipsync(face, sentences=tuple(text) if text else SENTENCES, voice=voice, rate_wpm=rate,
                              frame_rate=fps, landmarks_path=landmarks)
    for row in report["sentences"]:
        a, b = row["coarticulated"], row["step"]
        out.print(f"{row['text'][:48]:48s}  r={a['correlation']:.2f} (step {b['correlation']:.2f})  "
                  f"timing {a['timing_centre_mean_abs_ms']:.0f} ms (step {b['timing_centre_mean_abs_ms']:.0f} ms)",
                  markup=False, highlight=False)
    summary = report["summary"]["coarticulated"]
    out.print(f"mean r = {summary['correlation_mean']:.2f}, min {summary['correlation_min']:.2f} (target >= 0.6); "
              f"viseme centre error {summary['timing_centre_mean_abs_ms']:.0f} ms, onset "
              f"{summary['timing_onset_mean_abs_ms']:.0f} ms", markup=False, highlight=False)
    if target is not None:
        with _staged(target) as staged:
            atomic_write_text(staged, json.dumps(report, indent=1) + "\n")
# --- end of speech ---------------------------------------------------------------------------------------------


# ===== rig / drive / evaluate rig (issue 17: ARKit blendshape rig from one registered neutral) =====
RigNamesOption = Annotated[str, typer.Option("--names", help="arkit: ARKit's 52 names (split ICT shapes summed, "
                                             "tongueOut absent); ict: ICT-FaceKit's 53.")]


@app.command("rig", rich_help_panel="4. Animation")
@user_errors
def rig_cmd(neutral: Annotated[Path, typer.Argument(metavar="NEUTRAL_REGISTERED", help="Registered neutral (.obj "
                                                    "from facereg register; its .reg.npz sidecar is used).")],
            out_path: Annotated[Path, typer.Option("-o", "--out", help="RIG.glb (one morph target per shape) or "
                                                   "a folder (neutral.obj + one OBJ per shape + rig.json).")],
            names: RigNamesOption = "arkit",
            unit: UnitOption = None,
            frame: FrameOption = "head",
            overwrite: OverwriteOption = False) -> None:
    """ARKit-ready blendshapes for a registered face: ICT-FaceKit's shapes by deformation transfer."""
    from facereg.animation.rig import NAME_SETS

    if names not in NAME_SETS:
        raise FaceRegError(f"unknown --names {names!r}; use arkit or ict")
    as_glb = _glb_or_folder(out_path, stem="RIG")
    _check_frame(frame)
    output = _claim(out_path, "rig", inputs=[neutral], folder=not as_glb, overwrite=overwrite)
    from facereg.animation.rig import lid_gaps, rig_from_file, write_rig_objs
    from facereg.export import write_glb

    rig = rig_from_file(neutral, names=names, unit=unit)
    with _staged(output) as staged:
        if as_glb:
            arguments = _in_head_frame(rig.glb_arguments(), frame, rig.base_name, what=neutral)
            write_glb(staged, **arguments, extras={"facereg": {"rig": {"names": names, "base": rig.base_name,
                                                                       "levels": rig.levels, "notes": rig.notes}}})
        else:
            write_rig_objs(staged, rig)
    rest = lid_gaps(rig.neutral, rig.base_name)
    blink = {side: lid_gaps(rig.neutral + rig.displacement(name), rig.base_name)[side]
             for side, name in (("right", "eyeBlinkRight" if names == "arkit" else "eyeBlink_R"),
                                ("left", "eyeBlinkLeft" if names == "arkit" else "eyeBlink_L"))}
    err.print(f"{out_path}: {len(rig.names)} shapes ({names}) in {rig.seconds:.1f} s; lid gap right "
              f"{rest['right']:.1f} -> {blink['right']:.1f} mm, left {rest['left']:.1f} -> {blink['left']:.1f} mm "
              "at eyeBlink = 1", highlight=False)
    for note in rig.notes:
        _say(f"note: {note}")


@app.command("drive", rich_help_panel="4. Animation")
@user_errors
def drive_cmd(rig_path: Annotated[Path, typer.Argument(metavar="RIG.glb", help="A rig GLB (facereg rig) with "
                                                       "ARKit-named morph targets.")],
              take: Annotated[Path, typer.Option("--arkit", help="Live Link Face CSV (Timecode, BlendShapeCount, the "
                                                 "52 columns, HeadYaw...) or a JSON list of {t, weights}.")],
              out_path: Annotated[Path, typer.Option("-o", "--out", help="OUT.glb (the rig + animation) or "
                                                     ".mp4/.gif (rendered).")],
              fps: Annotated[float, typer.Option(min=1.0, max=240.0, help="Frames per second of the output.")] = 30.0,
              take_fps: Annotated[Optional[float], typer.Option(min=1.0, max=240.0, help="Rate the CSV's timecode "
                                                                "frames count in (default: guessed, e.g. 60).")] = None,
              head: Annotated[bool, typer.Option(help="Apply the take's head rotation.")] = True,
              size: SizeOption = 384,
              overwrite: OverwriteOption = False) -> None:
    """Play an ARKit take (Live Link Face CSV or JSON frames) on a rig: animated GLB or video."""
    from facereg.export.drive import OUTPUT_SUFFIXES, drive, write_driven

    _check_suffix(out_path, OUTPUT_SUFFIXES, "output")
    _check_memory(f"--size {size}", (2 * size) ** 2 * 64, "use a smaller --size")
    target = _claim(out_path, "drive", inputs=[rig_path, take], overwrite=overwrite)
    driven = drive(rig_path, take, fps=fps, take_fps=take_fps, head=head)
    if out_path.suffix.lower() != ".glb":
        _check_memory(f"{driven.frame_count} frames at --size {size}", driven.frame_count * size * size * 3,
                      "use a shorter take, a lower --fps or a smaller --size")
    from facereg.render import rich_progress

    with rich_progress("Rendering", console=err.console) as progress, _staged(target) as staged:
        write_driven(staged, driven, size=size, progress=progress)
    head_note = ", head rotation" if driven.rotations is not None else ""
    err.print(f"{out_path}: {driven.frame_count} frames at {driven.fps:g} fps, {len(driven.used)} of "
              f"{len(driven.rig.target_names)} shapes driven{head_note}", highlight=False)
    if driven.dropped:
        _say(f"note: the rig has no {', '.join(driven.dropped)}; those weights were dropped")


@evaluate_app.command("rig")
@user_errors
def evaluate_rig_cmd(people: Annotated[int, typer.Option(min=1, max=100, help="Synthetic people to scan.")] = 2,
                     seed: Annotated[int, typer.Option(min=0, max=2**31 - 1, help="Identity and pose seed.")] = 0,
                     shapes: Annotated[Optional[str], typer.Option(help="Comma-separated ARKit shapes "
                                                                   "(default: the 51 ICT has).")] = None,
                     out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write the report "
                                                                      "(JSON) here.")] = None,
                     overwrite: OverwriteOption = False) -> None:
    """Rig synthetic people and compare every shape with its registered scan (vs no motion)."""
    import json

    from facereg.animation.arkit import ARKIT_FROM_ICT

    names = None
    if shapes:
        names = [n.strip() for n in shapes.split(",") if n.strip()]
        bad = [n for n in names if not ARKIT_FROM_ICT.get(n)]
        if bad:
            raise FaceRegError(f"--shapes: {bad[0]!r} is not an ARKit shape ICT-FaceKit has; use names like "
                               "eyeBlinkLeft,jawOpen")
    target = _claim(out_path, "evaluate rig", overwrite=overwrite) if out_path else None
    from rich.progress import Progress

    from facereg.datasets.rig_evaluate import evaluate_rig
    from facereg.io.atomic import atomic_write_text

    with Progress(console=err.console, transient=True, disable=not err.console.is_terminal) as bar:
        task = bar.add_task("Scanning and registering", total=None)
        evaluation = evaluate_rig(people=people, seed=seed, names=names,
                                  progress=lambda done, total: bar.update(task, completed=done, total=total))
    out.print(evaluation.markdown(), markup=False, highlight=False)
    summary = evaluation.summary()
    out.print(f"max rig / no-motion ratio {summary['max_ratio']:.2f} ({summary['worst_shape']}), mean rig error "
              f"{summary['mean_transfer_mm']:.2f} mm", markup=False, highlight=False)
    if target is not None:
        with _staged(target) as staged:
            atomic_write_text(staged, json.dumps({"summary": summary, "per_shape": evaluation.per_shape(),
                                                  "per_person": evaluation.people}, indent=1, default=float) + "\n")


# ===== end of rig / drive block ======================================================================


# Sub-apps last: help panels appear in the order commands are first registered.
app.add_typer(landmarks_app, name="landmarks", rich_help_panel="2. Landmarks")
app.add_typer(mpeg4_app, name="mpeg4", rich_help_panel="4. Animation")
app.add_typer(data_app, name="data", rich_help_panel="5. Data and evaluation")
app.add_typer(evaluate_app, name="evaluate", rich_help_panel="5. Data and evaluation")
app.add_typer(ict_app, name="ict", rich_help_panel="5. Data and evaluation")
# Last: --json and --quiet on every command registered above (keep this the module's last line).
_add_script_options(app)
