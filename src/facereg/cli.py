"""The `facereg` command line: each command parses options, calls one library function, reports.

User errors (FaceRegError) print one line ``error: <file>: <what is wrong and what to do>`` to
stderr and exit with status 2; progress goes to stderr too.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from facereg import __version__
from facereg.errors import FaceRegError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Raw textured 3D face scans to animated faces (structural registration).")
data_app = typer.Typer(no_args_is_help=True, help="Sample data and the synthetic scan database.")
evaluate_app = typer.Typer(no_args_is_help=True, help="Measure landmarking, registration, transfer.")
mpeg4_app = typer.Typer(no_args_is_help=True, help="MPEG-4 parametric animation.")

err = Console(stderr=True, soft_wrap=True, markup=False, highlight=False)
out = Console(soft_wrap=True, markup=False, highlight=False)   # plain, unwrapped: read by scripts

UnitOption = Annotated[Optional[str], typer.Option("--unit", help="Unit of the input mesh: m, cm, mm "
                                                   "or um (guessed from its size when omitted).")]


def user_errors(function):
    """Turn FaceRegError into one line on stderr and its exit status (2, or 3 for an untrusted result)."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except FaceRegError as exc:
            err.print(f"error: {exc}", soft_wrap=True, markup=False, highlight=False)
            raise typer.Exit(code=exc.exit_code) from None

    return wrapper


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
    from facereg.mesh import mesh_report
    from facereg.units import MM_PER_UNIT

    loaded = load_mesh(mesh, unit=unit)
    report = mesh_report(loaded)
    factor = MM_PER_UNIT[report.source_unit]
    size = report.bbox_max_mm - report.bbox_min_mm
    guessed = "given" if unit else "guessed"
    color = {"texture": f"UVs + texture ({report.texture_size[0]}x{report.texture_size[1]} px, "
                        f"{report.uv_count} UVs)" if report.texture_size else "UVs, no texture",
             "vertex": "per-vertex RGB colours",
             "false-colour": "per-vertex false colours (not skin; ignored for appearance)",
             "none": "none"}[report.color_kind]
    if report.color_kind == "none" and report.uv_count:
        color = f"UVs ({report.uv_count}) but no texture image"
    lines = [
        f"file:            {mesh}",
        f"vertices:        {report.vertex_count}",
        f"faces:           {report.face_count} triangles",
        f"unit:            {report.source_unit} ({guessed}); shown below in mm",
        "bounding box:    min ({:.2f}, {:.2f}, {:.2f})  max ({:.2f}, {:.2f}, {:.2f})".format(
            *report.bbox_min_mm, *report.bbox_max_mm),
        "size:            {:.1f} x {:.1f} x {:.1f} mm ({:g} x {:g} x {:g} {})".format(
            *size, *(round(float(s) / factor, 3) for s in size), report.source_unit),
        f"colour:          {color}",
        f"boundary loops:  {report.boundary_loops}",
        f"components:      {report.components}",
        f"degenerate faces: {report.degenerate_faces}",
    ]
    if report.unused_vertices:
        lines.append(f"unused vertices: {report.unused_vertices}")
    out.print("\n".join(lines), highlight=False, markup=False)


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
        subjects: Annotated[int, typer.Option(help="Number of people (s00, s01, ...).")] = 30,
        seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same bytes.")] = 0,
        width: Annotated[int, typer.Option(help="Range image width in pixels.")] = 300,
        height: Annotated[int, typer.Option(help="Range image height in pixels (300x360: ~55k vertices).")] = 360,
        noise: Annotated[float, typer.Option(help="Depth noise along each ray, standard deviation in mm.")] = 0.1,
        holes: Annotated[float, typer.Option(help="Mean number of random holes per scan.")] = 2.0,
        expressions: Annotated[Optional[str], typer.Option(
            help="Comma-separated subset of neutral,joy,sadness,surprise,anger,disgust,fear.")] = None,
        texture_scale: Annotated[int, typer.Option(help="Photo resolution as a multiple of the range image.")] = 2,
        workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
        progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
        framing: Annotated[str, typer.Option(help="Comma-separated framings mixed over the scans: face, head "
                                             "(scalp, hair, ears, neck), shoulders, profile (45-70 deg yaw).")]
        = "face,head,shoulders,profile",
        untextured_share: Annotated[float, typer.Option(help="Share of scans written geometry-only.")] = 0.25,
        pose: Annotated[str, typer.Option(help="Pose ranges: wide (yaw +-35, pitch/roll +-17.5 deg) or narrow "
                                          "(+-20/10/6: the paper-like database with --framing face "
                                          "--untextured-share 0).")] = "wide") -> None:
    """Synthesize raw textured scans of ICT-FaceKit people with exact ground truth (virtual scanner)."""
    from facereg.datasets.synth import EXPRESSIONS, POSE_RANGES, synthesize_dataset
    from facereg.errors import DatasetError

    chosen = tuple(e.strip() for e in expressions.split(",") if e.strip()) if expressions else EXPRESSIONS
    if pose not in POSE_RANGES:
        raise DatasetError(f"--pose must be one of {', '.join(POSE_RANGES)}, got {pose!r}")
    manifest = synthesize_dataset(out_dir, subjects=subjects, seed=seed, width=width, height=height,
                                  noise_mm=noise, holes=holes, expressions=chosen, texture_scale=texture_scale,
                                  workers=workers, progress=progress,
                                  framings=tuple(f.strip() for f in framing.split(",") if f.strip()),
                                  untextured_share=untextured_share, **POSE_RANGES[pose])
    out.print(str(manifest), highlight=False)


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
                 seed: Annotated[Optional[int], typer.Option(help="Random N(0,1) identity from this seed; "
                                                                  "the generic neutral if unset.")] = None,
                 expression: Annotated[Optional[list[str]], typer.Option(
                     help="NAME=WEIGHT with an ARKit shape name; repeatable.")] = None,
                 parts: Annotated[Optional[str], typer.Option(help="Comma-separated parts or groups "
                                                                   "(e.g. scan = skin + eyeballs).")] = None) -> None:
    """Write one ICT model instance (mm, UVs kept)."""
    from facereg.io import save_mesh
    from facereg.models.ict import load_ict

    model = load_ict(source)
    weights = {}
    for item in expression or []:
        name, _, value = item.partition("=")
        try:
            weights[name] = float(value)
        except ValueError:
            weights[name] = None
        if name not in model.expression_names or weights[name] is None:
            raise FaceRegError(f"bad --expression {item!r}; use NAME=WEIGHT with NAME one of "
                               f"{', '.join(model.expression_names)}")
    part_list = parts.split(",") if parts else None
    if part_list:
        try:
            model.part_names(part_list)
        except ValueError as exc:
            raise FaceRegError(str(exc)) from None
    identity = None if seed is None else model.random_identity_weights(seed)
    save_mesh(out_path, model.instance_mesh(identity, weights, parts=part_list))
    out.print(str(out_path), highlight=False)


@app.command(rich_help_panel="1. Scans")
@user_errors
def render(input_path: Annotated[Path, typer.Argument(metavar="INPUT", help="Mesh (.obj, .ply, .stl, .glb). "
                                                      "An animated .glb renders its animation.")],
           output: Annotated[Path, typer.Option("-o", "--output", help="Output .png (still) or .gif/.mp4 "
                                                "(turntable, or the animation of an animated .glb).")],
           yaw: Annotated[float, typer.Option(help="Camera yaw, degrees; + moves the camera toward +x.")] = 0.0,
           pitch: Annotated[float, typer.Option(help="Camera pitch, degrees; + looks down from above.")] = 0.0,
           size: Annotated[int, typer.Option(help="Image width and height, pixels.")] = 512,
           frames: Annotated[int, typer.Option(help="Turntable frames for .gif/.mp4.")] = 36,
           fps: Annotated[float, typer.Option(help="Video frames per second.")] = 24.0,
           turntable_video: Annotated[bool, typer.Option("--turntable/--no-turntable",
                                                         help="For an animated .glb: a turntable instead of its animation.")] = False,
           antialias: Annotated[int, typer.Option(help="Supersampling factor per axis.")] = 2,
           unit: UnitOption = None) -> None:
    """Render a mesh with the CPU renderer: a still, a turntable video, or a GLB's morph animation."""
    from facereg.export.preview import render_file

    render_file(input_path, output, yaw_deg=yaw, pitch_deg=pitch, size=size, frame_count=frames, fps=fps,
                turntable_video=turntable_video, antialias=antialias, unit=unit, console=err)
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
        fps: Annotated[float, typer.Option(help="Frames per second.")] = 25.0,
        phoneme_duration: Annotated[float, typer.Option(help="Seconds per phoneme without its own.")] = 0.1,
        transition: Annotated[float, typer.Option(help="Cross-fade between visemes, seconds.")] = 0.06,
        alphabet: Annotated[str, typer.Option(help="auto, sampa or arpabet.")] = "auto",
        expand: Annotated[bool, typer.Option(help="Write low-level FAPs instead of FAP 1.")] = False) -> None:
    """Write a viseme track (FAP 1, or expanded low-level FAPs) for a phoneme string as a .fap file."""
    from facereg.io.fap import fap_stream_from_amplitudes, write_fap
    from facereg.mpeg4.recipes import expand_high_level, phonemes_to_fap_stream

    if alphabet not in ("auto", "sampa", "arpabet"):
        raise FaceRegError(f"unknown --alphabet {alphabet!r}; use auto, sampa or arpabet")
    stream = phonemes_to_fap_stream(phonemes, frame_rate=fps, phoneme_duration_s=phoneme_duration,
                                    transition_s=transition, alphabet=alphabet)
    if expand:
        stream = fap_stream_from_amplitudes(expand_high_level(stream), frame_rate=fps, name="visemes")
    write_fap(out_path, stream)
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
                                                      "pipeline).")] = True) -> None:
    """Find the model's landmarks on INPUT_MESH by structural graph matching (paper III.A)."""
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks_on, write_landmarks
    from facereg.landmarks.match import APPEARANCES, match_landmarks

    if appearance not in APPEARANCES:
        raise FaceRegError(f"unknown --appearance {appearance!r}; use {' or '.join(APPEARANCES)}")
    model_mesh = load_mesh(model, unit=model_unit)
    model_lm = read_landmarks_on(model_landmarks, model_mesh)
    scan = load_mesh(input_mesh, unit=unit)
    fixed = read_landmarks_on(pinned, scan) if pinned else None
    result = match_landmarks(model_mesh, model_lm, scan, pinned=fixed, lam=lam, lam_a=lam_a, lam_s=lam_s,
                             appearance=appearance, deform=deform)
    write_landmarks(out_path, result.landmarks, unit="mm" if out_path.suffix.lower() == ".json" else scan.source_unit,
                    mesh_name=input_mesh.name)
    confidence = result.landmarks.extras["confidence"]
    err.print(f"{out_path}: {len(confidence)} landmarks; {int((confidence < 0.1).sum())} with low confidence "
              f"(check them with `facereg correct`)", highlight=False)


@app.command("correct", rich_help_panel="2. Landmarks")
@user_errors
def correct_cmd(input_mesh: Annotated[Path, typer.Argument(metavar="INPUT_MESH", help="The scan whose landmarks to correct.")],
                landmarks_path: Annotated[Path, typer.Argument(metavar="LANDMARKS", help="Its landmarks (.json, .pp, .ljson), "
                                                               "e.g. the output of `facereg landmark`.")],
                out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Where Save writes (default: "
                                                                 "LANDMARKS itself is never overwritten: STEM.corrected.json).")] = None,
                model: Annotated[Optional[Path], typer.Option(help="Model mesh, to re-run the matching around pinned landmarks.")] = None,
                model_landmarks: Annotated[Optional[Path], typer.Option(help="The model's landmarks.")] = None,
                port: Annotated[int, typer.Option(help="Port on 127.0.0.1 (0 = any free port).")] = 0,
                open_browser: Annotated[bool, typer.Option("--browser/--no-browser", help="Open the page in a browser.")] = True,
                unit: UnitOption = None) -> None:
    """Inspect matched landmarks in 3D in the browser, re-mark wrong ones, re-run the matching with them pinned."""
    import webbrowser

    from facereg.viewer.session import open_session
    from facereg.viewer.server import serve

    session = open_session(input_mesh, landmarks_path, out_path=out_path, model_path=model,
                           model_landmarks_path=model_landmarks, unit=unit)
    server = serve(session, port=port)
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    err.print(f"correction tool at {url} (Ctrl+C to stop); Save writes {session.out_path}", highlight=False)
    if open_browser:
        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


@app.command("register", rich_help_panel="3. Registration")
@user_errors
def register_cmd(input_mesh: Annotated[Path, typer.Argument(metavar="INPUT_MESH", help="Raw scan (.obj, .ply, ...).")],
                 landmarks_path: Annotated[Path, typer.Argument(metavar="LANDMARKS", help="Landmarks (.json, .pp, .ljson).")],
                 out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .obj in the shared topology "
                                                        "(+ .mtl/.png and a .reg.npz sidecar of vertex flags).")],
                 levels: Annotated[int, typer.Option(help="Subdivision levels (each splits every triangle in 4).")] = 4,
                 base: Annotated[Optional[str], typer.Option(help="Base model: ibug68, facereg48 or a base JSON "
                                                             "(default: by the landmarks' scheme).")] = None,
                 unit: UnitOption = None) -> None:
    """Register a scan into the shared topology: base triangulation, subdivision, projection (paper III.B)."""
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks_on
    from facereg.registration import register as register_scan
    from facereg.registration.dataset import save_registration

    mesh = load_mesh(input_mesh, unit=unit)
    landmarks = read_landmarks_on(landmarks_path, mesh)
    registration = register_scan(mesh, landmarks, base=base, levels=levels)
    save_registration(out_path, registration, mesh)
    counts = registration.status_counts()
    err.print(f"{out_path}: {registration.vertex_count} vertices, coverage {registration.coverage:.1%}, "
              f"{registration.fold_count} fold-overs, flags {counts}", highlight=False)


@app.command("register-dataset", rich_help_panel="3. Registration")
@user_errors
def register_dataset_cmd(dataset: Annotated[Path, typer.Argument(help="Scan folder (facereg data synth layout).")],
                         out_dir: Annotated[Path, typer.Option("--out", help="Registered dataset folder to write.")],
                         landmarks: Annotated[str, typer.Option(help="truth (the landmark files) or auto "
                                                                "(structural matching from the first neutral).")] = "truth",
                         levels: Annotated[int, typer.Option(help="Subdivision levels.")] = 4,
                         base: Annotated[str, typer.Option(help="ibug68, facereg48 or a base JSON.")] = "ibug68",
                         workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
                         write_obj: Annotated[bool, typer.Option(help="Also write a textured OBJ per scan.")] = True) -> None:
    """Landmark and register every scan of a dataset into one shared topology, in parallel."""
    from rich.progress import Progress

    from facereg.registration.dataset import register_dataset

    if landmarks not in ("truth", "auto"):
        raise FaceRegError(f"unknown --landmarks {landmarks!r}; use truth or auto")
    with Progress(console=err, transient=True) as bar:
        task = bar.add_task("Registering", total=None)
        registered = register_dataset(dataset, out_dir, landmarks=landmarks, base=base, levels=levels,
                                      workers=workers, write_obj=write_obj,
                                      progress=lambda done, total: bar.update(task, completed=done, total=total))
    err.print(f"{out_dir}: {len(registered.subjects)} people x {len(registered.expressions)} expressions",
              highlight=False)


@app.command("animate", rich_help_panel="4. Animation")
@user_errors
def animate(person: Annotated[str, typer.Argument(help="Person (subject folder) in the registered dataset.")],
            out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .glb (morph targets + animation).")],
            dataset: Annotated[Path, typer.Option(help="Registered-dataset folder.")] = Path("registered"),
            sequence: Annotated[Optional[str], typer.Option(help="Comma-separated keyposes, e.g. "
                      "neutral,joy,neutral,surprise (default: every expression from and back to neutral).")] = None,
            fps: Annotated[float, typer.Option(help="Samples per second.")] = 30.0,
            hold: Annotated[float, typer.Option(help="Seconds each keypose is held.")] = 0.5,
            transition: Annotated[float, typer.Option(help="Seconds of each blend.")] = 0.5,
            ease: Annotated[str, typer.Option(help="linear or ease-in-out.")] = "linear",
            obj_sequence: Annotated[Optional[Path], typer.Option(help="Also write one OBJ per frame here.")] = None) -> None:
    """Interpolate a person's registered expressions (paper fig. 9) into an animated GLB."""
    from facereg.animation import animate_person
    from facereg.export import write_glb, write_obj_sequence

    if ease not in ("linear", "ease-in-out"):
        raise FaceRegError(f"unknown --ease {ease!r}; use linear or ease-in-out")
    anim = animate_person(dataset, person, sequence=sequence.split(",") if sequence else None, fps=fps,
                          hold_s=hold, transition_s=transition, ease=ease)
    info = write_glb(out_path, **anim.glb_arguments())
    if obj_sequence is not None:
        write_obj_sequence(obj_sequence, anim.frames(), anim.faces, uv=anim.uv, face_uv=anim.face_uv,
                           texture=anim.texture)
    err.print(f"{out_path}: {len(info.target_names)} morph targets, {len(anim.times_s)} keyframes, "
              f"{anim.times_s[-1]:.1f} s", highlight=False)


@app.command("transfer", rich_help_panel="4. Animation")
@user_errors
def transfer(out_path: Annotated[Path, typer.Option("-o", "--out", help="OUT.glb (one morph target per "
                                                    "expression) or a folder (one OBJ per expression).")],
             source: Annotated[Optional[list[Path]], typer.Option(help="Registered source expression (.obj); repeatable.")] = None,
             source_neutral: Annotated[Optional[Path], typer.Option(help="Registered source neutral (.obj).")] = None,
             target: Annotated[Optional[Path], typer.Option(help="Registered target neutral (.obj).")] = None,
             dataset: Annotated[Optional[Path], typer.Option(help="Registered-dataset folder (with --source-person/--target-person).")] = None,
             source_person: Annotated[Optional[str], typer.Option(help="Source person in --dataset.")] = None,
             target_person: Annotated[Optional[str], typer.Option(help="Target person in --dataset.")] = None,
             method: Annotated[str, typer.Option(help="plain, scaled or deformation.")] = "plain",
             unit: UnitOption = None) -> None:
    """Apply one person's expressions to another registered neutral face (paper fig. 8)."""
    from facereg.animation import METHODS, transfer_expressions, transfer_person, write_expression_objs
    from facereg.export import write_glb

    if method not in METHODS:
        raise FaceRegError(f"unknown --method {method!r}; use one of {', '.join(METHODS)}")
    if dataset is not None:
        if not (source_person and target_person):
            raise FaceRegError("--dataset needs --source-person and --target-person")
        anim = transfer_person(dataset, source_person, target_person, method=method)
    else:
        if source_neutral is None or target is None or not source:
            raise FaceRegError("give --source-neutral, --source (repeatable) and --target, or --dataset")
        anim = transfer_expressions(source_neutral, source, target, method=method, unit=unit)
    if out_path.suffix.lower() == ".glb":
        write_glb(out_path, **anim.glb_arguments())
    else:
        write_expression_objs(out_path, anim)
    err.print(f"{out_path}: {', '.join(anim.target_names)} ({method})", highlight=False)


@app.command("caricature", rich_help_panel="4. Animation")
@user_errors
def caricature_cmd(out_path: Annotated[Path, typer.Option("-o", "--out", help="OUT.glb (morph from the mean "
                                                          "to the caricature) or .obj/.ply (static caricature).")],
                   dataset: Annotated[Path, typer.Option(help="Registered-dataset folder (its mean face).")],
                   person: Annotated[str, typer.Option(help="Person to caricature.")],
                   factor: Annotated[float, typer.Option(help="0 = mean face, 1 = the person, >1 exaggerates.")] = 1.5,
                   scale: Annotated[bool, typer.Option(help="Similarity (size-free) mean instead of rigid.")] = False) -> None:
    """Exaggerate a person's difference from the dataset's mean face (paper fig. 10)."""
    from facereg.animation import caricature
    from facereg.export import write_glb
    from facereg.io import save_mesh
    from facereg.mesh import FaceMesh

    result = caricature(dataset, person, factor=factor, allow_scale=scale)
    if out_path.suffix.lower() == ".glb":
        write_glb(out_path, **result.animation.glb_arguments())
    else:
        a = result.animation
        save_mesh(out_path, FaceMesh(result.vertices, a.faces, uv=a.uv, face_uv=a.face_uv, texture=a.texture))
    err.print(f"{out_path}: caricature of {person} x{factor} against the mean of {len(result.people)} people",
              highlight=False)


@evaluate_app.command("transfer")
@user_errors
def evaluate_transfer_cmd(dataset: Annotated[Path, typer.Argument(help="Registered-dataset folder.")],
                          pairs: Annotated[int, typer.Option(help="Number of person pairs A -> B.")] = 6,
                          out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write the Markdown table here.")] = None) -> None:
    """Transfer every expression A -> B and compare with B's registered one (mean / p95 mm)."""
    from facereg.animation import evaluate_transfer
    from facereg.io.atomic import atomic_write_text

    table = evaluate_transfer(dataset, max_pairs=pairs).markdown()
    out.print(table, markup=False, highlight=False)
    if out_path is not None:
        atomic_write_text(out_path, table + "\n")


@evaluate_app.command("registration")
@user_errors
def evaluate_registration_cmd(dataset: Annotated[Path, typer.Argument(help="Scan folder with ground truth.")],
                              registered: Annotated[Path, typer.Option(help="Its registered dataset folder.")],
                              out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write the report (JSON) here.")] = None) -> None:
    """Correspondence error against the ground truth (per zone), surface distance, coverage, fold-overs."""
    import json

    from facereg.io.atomic import atomic_write_text
    from facereg.registration.evaluate import evaluate_registration, format_registration_report

    report = evaluate_registration(dataset, registered)
    out.print(format_registration_report(report), highlight=False, markup=False)
    if out_path is not None:
        atomic_write_text(out_path, json.dumps(report, indent=1, default=str) + "\n")


FaceOption = Annotated[Path, typer.Option("--face", help="Registered OBJ (landmark file or .reg.npz beside it), "
                                          "or any face mesh with STEM.landmarks.json/.ljson/.pp beside it.")]
LandmarksOption = Annotated[Optional[Path], typer.Option("--landmarks", help="iBUG-68 landmarks of --face.")]
AnimationOutOption = Annotated[Path, typer.Option("-o", "--out", help="Output .glb (morph targets + animation) "
                                                  "or .mp4/.gif (rendered).")]
SizeOption = Annotated[int, typer.Option(help="Video frame size in pixels.")]


def _write_mpeg4(path: Path, animation, *, size: int) -> None:
    from facereg.export.animation import write_mpeg4_animation
    from facereg.render import rich_progress

    with rich_progress("Rendering", console=err) as progress:
        write_mpeg4_animation(path, animation, size=size, progress=progress)
    note = f"; not on a surface face: FAPs {list(animation.unsupported)}" if animation.unsupported else ""
    err.print(f"wrote {path}: {animation.frame_count} frames, {len(animation.targets)} morph targets{note}",
              highlight=False)


@mpeg4_app.command("expression")
@user_errors
def mpeg4_expression_cmd(name: Annotated[str, typer.Argument(help="joy, sadness, anger, fear, disgust or surprise.")],
                         face: FaceOption, out_path: AnimationOutOption, landmarks: LandmarksOption = None,
                         intensity: Annotated[float, typer.Option(help="1 = the full recipe.")] = 1.0,
                         duration: Annotated[float, typer.Option(help="Seconds, neutral -> expression -> neutral.")] = 2.0,
                         size: SizeOption = 512) -> None:
    """Show an MPEG-4 expression (FAP 2 recipe) on a face (paper fig. 12-13)."""
    from facereg.mpeg4.animate import mpeg4_expression
    from facereg.mpeg4.face import load_face

    _write_mpeg4(out_path, mpeg4_expression(load_face(face, landmarks_path=landmarks), name, intensity=intensity,
                                            duration_s=duration), size=size)


@mpeg4_app.command("visemes")
@user_errors
def mpeg4_visemes_cmd(phonemes: Annotated[str, typer.Argument(help='Phonemes, e.g. "h @ l @U" or "HH AH0 L OW1".')],
                      face: FaceOption, out_path: AnimationOutOption, landmarks: LandmarksOption = None,
                      fps: Annotated[float, typer.Option(help="Frames per second.")] = 25.0,
                      phoneme_duration: Annotated[float, typer.Option(help="Seconds per phoneme.")] = 0.12,
                      size: SizeOption = 512) -> None:
    """Speak a phoneme string with MPEG-4 visemes on a face."""
    from facereg.mpeg4.animate import mpeg4_visemes
    from facereg.mpeg4.face import load_face

    _write_mpeg4(out_path, mpeg4_visemes(phonemes, face=load_face(face, landmarks_path=landmarks), frame_rate=fps,
                                         phoneme_duration_s=phoneme_duration), size=size)


@mpeg4_app.command("play")
@user_errors
def mpeg4_play_cmd(fap_file: Annotated[Path, typer.Argument(metavar="FILE.fap", help="ASCII MPEG-4 .fap stream.")],
                   face: FaceOption, out_path: AnimationOutOption, landmarks: LandmarksOption = None,
                   size: SizeOption = 512) -> None:
    """Play a real .fap stream on a face (GLB or video)."""
    from facereg.mpeg4.animate import mpeg4_play
    from facereg.mpeg4.face import load_face

    _write_mpeg4(out_path, mpeg4_play(fap_file, face=load_face(face, landmarks_path=landmarks)), size=size)


@mpeg4_app.command("fit")
@user_errors
def mpeg4_fit_cmd(expression: Annotated[Path, typer.Argument(metavar="EXPRESSION_REGISTERED",
                                                             help="Registered expression scan (.obj).")],
                  neutral: Annotated[Path, typer.Option("--neutral", help="Registered neutral of the same person.")],
                  out_path: Annotated[Path, typer.Option("-o", "--out", help="Output .fap file.")]) -> None:
    """The FAP values that best reproduce a registered expression (least squares over the FAP basis)."""
    from facereg.mpeg4.animate import mpeg4_fit

    fit = mpeg4_fit(expression, neutral=neutral, out=out_path)
    err.print(f"wrote {out_path}: {int((abs(fit.values) >= 0.5).sum())} FAPs; RMS {fit.rms_mm:.2f} mm "
              f"(no motion {fit.baseline_rms_mm:.2f} mm)", highlight=False)


@evaluate_app.command("mpeg4")
@user_errors
def evaluate_mpeg4_cmd(dataset: Annotated[Optional[Path], typer.Argument(help="Registered dataset or synth "
                                                                        "database; omit for ICT instances.")] = None,
                       subjects: Annotated[Optional[int], typer.Option(help="Only the first N subjects.")] = None,
                       out_path: Annotated[Optional[Path], typer.Option("-o", "--out", help="Also write JSON here.")] = None) -> None:
    """Fit FAPs to every expression against its neutral: RMS / mean / p95 mm against no motion."""
    import json

    from facereg.io.atomic import atomic_write_text
    from facereg.mpeg4.evaluate import evaluate_mpeg4, format_table

    result = evaluate_mpeg4(dataset, subjects=subjects)
    out.print(format_table(result), markup=False, highlight=False)
    if out_path is not None:
        atomic_write_text(out_path, json.dumps(result, indent=1) + "\n")


@evaluate_app.command("landmarks")
@user_errors
def evaluate_landmarks_cmd(dataset: Annotated[Path, typer.Argument(help="Synthetic scan database folder.")],
                           out_dir: Annotated[Path, typer.Option("--out", help="Folder for landmarks.md/.json and the error pictures.")] = Path("eval"),
                           subjects: Annotated[Optional[int], typer.Option(help="Use only the first N subjects.")] = None,
                           real_case: Annotated[bool, typer.Option("--real-case/--no-real-case", help="Also landmark "
                                                                   "james.obj from the menpo3d template and compare "
                                                                   "with james's own landmarks.")] = True) -> None:
    """The paper's protocols II and III (Tables II and III) on a synthetic database, beside the paper's numbers."""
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
                  f"from the true contour ({out_dir / 'real_case.json'})", markup=False, highlight=False)


# Sub-apps last: help panels appear in the order commands are first registered.
app.add_typer(mpeg4_app, name="mpeg4", rich_help_panel="4. Animation")
app.add_typer(data_app, name="data", rich_help_panel="5. Data and evaluation")
app.add_typer(evaluate_app, name="evaluate", rich_help_panel="5. Data and evaluation")
app.add_typer(ict_app, name="ict", rich_help_panel="5. Data and evaluation")
