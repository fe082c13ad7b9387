"""`make demo`: the main pipeline on the sample data, with its results and pictures.

Run as ``python -m facereg.demo --out out/demo``. Steps (each writes into the output folder):

1. the menpo3d sample (james scan, template) fetched into the cache; `facereg info` of both;
2. structural landmarking: the template (model, hand-marked landmarks) -> james, scored against
   james's own landmarks; a picture of matched vs true landmarks;
3. dense registration of james and the template into one shared topology (renders);
4. caricature of james against the template (a mean face): GLB morph + contact sheet;
5. where the ICT-FaceKit data is present: a small synthetic scan database, its registration,
   interpolation of one person's expressions (GLB + MP4) and transfer of them onto james;
6. MPEG-4: the six parametric expressions on james and the registered synthetic people (picture
   sheets), and playback of a real .fap file on james and on a registered synthetic scan;
7. where espeak-ng is installed: ``talking_james.mp4``, registered james speaking a sentence with its
   audio track (``facereg speak``);
8. ``README.md`` and ``results.json`` with the figures measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console

from facereg.errors import FaceRegError

console = Console(stderr=True)


class _Log:
    def __init__(self):
        self.lines: list[str] = []
        self.results: dict = {}

    def step(self, title: str):
        console.rule(title)
        self.lines += ["", f"## {title}", ""]

    def say(self, text: str):
        console.print(text, highlight=False, markup=False)
        self.lines.append(text)


def _picture_row(images, labels, *, title=None):
    from facereg.render import contact_sheet

    return contact_sheet([images], col_labels=labels, row_labels=[title] if title else None)


def run_demo(out_dir: Path, *, subjects: int = 3, levels: int = 4, size: int = 384) -> Path:
    """Run every demo step into `out_dir`; returns the README path."""
    from facereg.animation import caricature_animation, mean_onto, reliable_vertices
    from facereg.datasets.sample import load_sample
    from facereg.export import write_glb
    from facereg.io.landmarks import write_landmarks
    from facereg.mesh import mesh_report
    from facereg.registration import register
    from facereg.registration.dataset import save_registration
    from facereg.render import render_mesh, save_png
    from facereg.render.overlay import render_with_points
    from facereg.render.sheets import caricature_sheet

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = _Log()
    started = time.perf_counter()

    # 1. Sample data ------------------------------------------------------------------------------
    log.step("1. Sample data")
    sample = load_sample()
    for name, mesh in (("james.obj", sample.james), ("template.ply", sample.template)):
        report = mesh_report(mesh)
        log.say(f"- `{name}`: {report.vertex_count} vertices, {report.face_count} faces, unit "
                f"{report.source_unit} (guessed), colour {report.color_kind}, "
                f"{report.boundary_loops} boundary loops, {report.components} components")
    write_landmarks(out_dir / "james.truth.pp", sample.james_landmarks, unit="mm", mesh_name="james.obj")

    # 2. Landmarking --------------------------------------------------------------------------------
    log.step("2. Structural landmarking: template -> james")
    from facereg.landmarks.match import match_landmarks

    from facereg.landmarks.evaluate import real_case_errors

    t0 = time.perf_counter()
    # as `facereg landmark` by default: fused with the 2-D detector when facereg[detector] is installed
    match = match_landmarks(sample.template, sample.template_landmarks, sample.james, detector="auto")
    seconds = time.perf_counter() - t0
    matched = match.landmarks
    fused = matched.extras.get("detector_found")
    how = ("structural matching alone (facereg[detector] is not installed)" if fused is None else
           f"structural matching, {int(np.asarray(fused).sum())} of them fused with the 2-D detector")
    truth = sample.james.closest_points(sample.james_landmarks.positions).points
    report = real_case_errors(matched.positions, truth)
    iod = float(np.linalg.norm(truth[36] - truth[45]))
    write_landmarks(out_dir / "james.matched.json", matched)
    write_landmarks(out_dir / "james.matched.pp", matched, unit="mm", mesh_name="james.obj")
    picture = render_with_points(sample.james.vertices, sample.james.faces,
                                 [(truth, (40, 220, 60)), (matched.positions, (230, 40, 40))],
                                 lines=[(truth, matched.positions, (255, 255, 0))], fit_to=truth, size=640,
                                 uv=sample.james.uv, face_uv=sample.james.face_uv, texture=sample.james.texture)
    save_png(out_dir / "landmarks_template_to_james.png", picture)
    log.results["landmarks"] = {**{k: v for k, v in report.items() if k != "per_landmark_error_mm"},
                                "seconds": seconds}
    log.say(f"68 landmarks found in {seconds:.1f} s by {how}: mean error {report['mean_error_mm']:.2f} mm (median "
            f"{report['median_error_mm']:.2f}), NME {report['nme_pct']:.1f} %, mismatches (> 0.1 x outer IOD = "
            f"{0.1 * iod:.1f} mm) {report['mismatch_pct']:.1f} %; the 51 inner points {report['inner51_mean_error_mm']:.2f} mm "
            f"({report['inner51_mismatch_pct']:.1f} % mismatches), the jaw points {report['jaw_to_contour_mean_mm']:.1f} mm "
            "from the polyline of james's own jaw points. "
            "Picture: `landmarks_template_to_james.png` "
            "(green truth, red matched). Files: `james.matched.json`, `james.matched.pp` (MeshLab).")

    # 3. Registration -------------------------------------------------------------------------------
    log.step("3. Dense registration by subdivision")
    registered = {}
    for name, mesh, landmarks in (("james", sample.james, sample.james_landmarks),
                                  ("template", sample.template, sample.template_landmarks)):
        t0 = time.perf_counter()
        registration = register(mesh, landmarks, base="ibug68", levels=levels)
        seconds = time.perf_counter() - t0
        save_registration(out_dir / f"{name}.registered.obj", registration, mesh)
        registered[name] = registration
        counts = registration.status_counts()
        log.say(f"- {name}: {registration.vertex_count} vertices in {seconds:.1f} s, coverage "
                f"{registration.coverage:.1%}, fold-overs {registration.fold_count}, flags {counts}")
        log.results[f"registration_{name}"] = {"seconds": seconds, "coverage": registration.coverage,
                                               "fold_overs": registration.fold_count}
    same = np.array_equal(registered["james"].faces, registered["template"].faces)
    log.say(f"Same faces array for both: {same} (vertex i is the same facial point).")
    james_reg = registered["james"].to_mesh(sample.james)
    renders = [render_mesh(sample.james.vertices, sample.james.faces, uv=sample.james.uv,
                           face_uv=sample.james.face_uv, texture=sample.james.texture, size=size),
               render_mesh(james_reg.vertices, james_reg.faces, uv=james_reg.uv, face_uv=james_reg.face_uv,
                           texture=james_reg.texture, size=size),
               render_mesh(registered["template"].vertices, registered["template"].faces, size=size)]
    save_png(out_dir / "registration.png", _picture_row(renders, ["raw james scan", "james registered",
                                                                  "template registered"]))

    # 4. Caricature ---------------------------------------------------------------------------------
    log.step("4. Caricature of james against the template (a mean face)")
    person = registered["james"].vertices
    mean = mean_onto(person, registered["template"].vertices)
    # The template stops above the brows: its forehead vertices are flagged outside and the
    # difference there is filled from the measured surface instead of being exaggerated.
    reliable = reliable_vertices(registered["james"].status, registered["template"].status)
    animation = caricature_animation(person, mean, james_reg.faces, factor=2.0, uv=james_reg.uv,
                                     face_uv=james_reg.face_uv, texture=james_reg.texture, reliable=reliable)
    write_glb(out_dir / "caricature_james.glb", **animation.glb_arguments())
    save_png(out_dir / "caricature.png",
             caricature_sheet(person, mean, james_reg.faces, factors=(0.0, 1.0, 1.5, 2.0), uv=james_reg.uv,
                              face_uv=james_reg.face_uv, texture=james_reg.texture, size=size // 2, views=[0, 25],
                              reliable=reliable))
    log.say("`caricature_james.glb`: morph from the template to james x2; `caricature.png`.")

    # 5. Synthetic database: interpolation and transfer --------------------------------------------
    log.step("5. Synthetic scans: interpolation and expression transfer onto james")
    try:
        from facereg.models.ict import load_ict

        load_ict()
        have_ict = True
    except FaceRegError as exc:
        have_ict = False
        log.say(f"Skipped: the ICT-FaceKit model is not available ({exc}).")
    if have_ict:
        _synthetic_steps(out_dir, log, sample, james_reg, registered["james"], subjects=subjects,
                         levels=levels, size=size)

    # 5b. ARKit rig ----------------------------------------------------------------------------------
    log.step("5b. An ARKit blendshape rig for james (ICT-FaceKit's shapes by deformation transfer)")
    if have_ict:
        _rig_steps(out_dir, log, size=size)
    else:
        log.say("Skipped: the ICT-FaceKit model is not available.")

    # 6. MPEG-4 -------------------------------------------------------------------------------------
    log.step("6. MPEG-4 parametric animation on james")
    _mpeg4_steps(out_dir, log, james_reg, sample, size=size)

    # 7. Speech ------------------------------------------------------------------------------------
    log.step("7. Speech: talking james (espeak-ng)")
    _speech_step(out_dir, log, size=size)

    log.results["total_seconds"] = time.perf_counter() - started
    (out_dir / "results.json").write_text(json.dumps(log.results, indent=1) + "\n")
    readme = out_dir / "README.md"
    readme.write_text("# facereg demo results\n\nWritten by `make demo` "
                      f"({log.results['total_seconds']:.0f} s). Figures are also in `results.json`.\n"
                      + "\n".join(log.lines) + "\n")
    console.print(f"wrote {readme}", highlight=False)
    return readme


def _synthetic_steps(out_dir, log, sample, james_mesh, james_registration, *, subjects, levels, size):
    from facereg.animation import animate_person, person_from_dataset, person_motion, transfer_motion
    from facereg.datasets.synth import synthesize_dataset
    from facereg.export import write_glb
    from facereg.registration.dataset import open_registered, register_dataset
    from facereg.render import save_png
    from facereg.render.sheets import animation_video, interpolation_sheet, transfer_sheet

    synth_dir = out_dir / "synth"
    t0 = time.perf_counter()
    synthesize_dataset(synth_dir, subjects=subjects, seed=0, workers=2, progress=True)
    log.say(f"Synthetic database: {subjects} people x 7 expressions in {time.perf_counter() - t0:.0f} s "
            "(`synth/preview.png`).")
    t0 = time.perf_counter()
    registered_dir = out_dir / "synth_registered"
    register_dataset(synth_dir, registered_dir, landmarks="truth", base="ibug68", levels=levels, workers=2)
    log.say(f"Registered with ground-truth landmarks in {time.perf_counter() - t0:.0f} s.")
    dataset = open_registered(registered_dir)
    source = dataset.subjects[0]

    animation = animate_person(dataset, source, fps=25, hold_s=0.4, transition_s=0.6, ease="ease-in-out")
    write_glb(out_dir / f"animation_{source}.glb", **animation.glb_arguments())
    animation_video(out_dir / f"animation_{source}.mp4", animation, fps=25, size=size // 4 * 4)
    save_png(out_dir / "interpolation.png",
             interpolation_sheet(animation, targets=["joy", "surprise", "anger"], size=size // 2))
    log.say(f"`animation_{source}.glb` / `.mp4`, `interpolation.png`: {source}'s registered expressions "
            f"interpolated ({len(animation.target_names)} morph targets, {animation.times_s[-1]:.1f} s).")

    motion = person_motion(person_from_dataset(dataset, source))
    moved = transfer_motion(motion, james_mesh, method="scaled", target_status=james_registration.status)
    write_glb(out_dir / "transfer_to_james.glb", **moved.glb_arguments())
    save_png(out_dir / "transfer.png", transfer_sheet(animation, [moved], labels=["james (scaled)"], size=size // 2))
    log.say("`transfer_to_james.glb` (one morph target per expression) and `transfer.png`: "
            f"{source}'s expressions transferred onto james (scaled transfer; unreliable vertices filled).")


def _rig_steps(out_dir, log, *, size):
    """``rig_james.glb`` (51 ARKit morph targets) and ``rig_james_sheet.png`` (the neutral and every shape)."""
    from facereg.animation.rig import lid_gaps, rig_from_file
    from facereg.export import write_glb
    from facereg.export.frame import in_frame, registered_head_frame
    from facereg.render import save_png
    from facereg.render.sheets import rig_sheet

    t0 = time.perf_counter()
    rig = rig_from_file(out_dir / "james.registered.obj")
    seconds = time.perf_counter() - t0
    arguments = in_frame(rig.glb_arguments(), registered_head_frame(rig.neutral, rig.base_name))
    write_glb(out_dir / "rig_james.glb", **arguments)
    save_png(out_dir / "rig_james_sheet.png",
             rig_sheet(rig.neutral, rig.faces, rig.names, rig.displacements, size=max(96, size // 3),
                       uv=rig.uv, face_uv=rig.face_uv, texture=rig.texture))
    rest = lid_gaps(rig.neutral, rig.base_name)
    blink = lid_gaps(rig.neutral + rig.displacement("eyeBlinkLeft") + rig.displacement("eyeBlinkRight"),
                     rig.base_name)
    log.results["rig"] = {"seconds": seconds, "transfer_seconds": rig.seconds, "shapes": len(rig.names),
                          "lid_gap_rest_mm": rest, "lid_gap_blink_mm": blink}
    log.say(f"{len(rig.names)} ARKit shapes in {seconds:.1f} s ({'; '.join(rig.notes)}); lid gap "
            f"{rest['right']:.1f} / {rest['left']:.1f} mm -> {blink['right']:.1f} / {blink['left']:.1f} mm with both "
            "eyeBlink at 1. `rig_james.glb` (morph targets named as ARKit's, head frame), "
            "`rig_james_sheet.png` (the neutral and every shape at weight 1).")


def _mpeg4_steps(out_dir, log, james_mesh, sample, *, size):
    from facereg.export.animation import write_mpeg4_animation
    from facereg.mpeg4.animate import mpeg4_expression, mpeg4_play, mpeg4_visemes
    from facereg.mpeg4.face import load_face
    from facereg.render import save_png
    from facereg.render.sheets import mpeg4_expression_sheet

    face = load_face(out_dir / "james.registered.obj")
    # james and the registered synthetic people (scans with holes and gaps), when step 5 made them
    people = {"james": face}
    for neutral in sorted((out_dir / "synth_registered").glob("s*/neutral.obj"))[:3]:
        people[neutral.parent.name] = load_face(neutral)
    save_png(out_dir / "mpeg4_expressions.png", mpeg4_expression_sheet(people, size=size // 2))
    save_png(out_dir / "mpeg4_expressions_shaded.png", mpeg4_expression_sheet(people, size=size // 2, shaded=True))
    f = face.fapu
    log.say(f"FAPU on registered james (mm): ES0 {f.es0_mm:.1f}, IRISD0 {f.irisd0_mm:.1f}, ENS0 {f.ens0_mm:.1f}, "
            f"MNS0 {f.mns0_mm:.1f}, MW0 {f.mw0_mm:.1f}. `mpeg4_expressions.png` (textured) and "
            "`mpeg4_expressions_shaded.png` (shape only): the six parametric expressions (paper fig. 13, "
            f"calibrated recipes) on {', '.join(people)}.")
    write_mpeg4_animation(out_dir / "mpeg4_joy.glb", mpeg4_expression(face, "joy"))
    speech = mpeg4_visemes("h @ l @U w 3: l d", face=face, frame_rate=25)
    write_mpeg4_animation(out_dir / "mpeg4_hello_world.mp4", speech, size=size // 4 * 4)
    log.say("`mpeg4_joy.glb` (joy as FAP morph targets) and `mpeg4_hello_world.mp4` (visemes for "
            "'hello world').")
    from facereg.paths import find_data, missing_data_hint

    samples = find_data("fap-samples")     # ../shared, or fetched by `facereg data fap-samples`
    fap = samples / "vreng" / "surp.fap" if samples else None
    if fap is not None and fap.is_file():
        played = mpeg4_play(fap, face=face)
        write_mpeg4_animation(out_dir / "mpeg4_play_surp.glb", played)
        write_mpeg4_animation(out_dir / "mpeg4_play_surp.mp4", played, size=size // 4 * 4)
        log.say(f"`mpeg4_play_surp.glb` / `.mp4`: the real VREng file surp.fap ({played.frame_count} frames) "
                "played on james.")
        for name, person in people.items():
            if name != "james":   # a registered scan with holes: its GLB must be validator-clean too
                write_mpeg4_animation(out_dir / f"mpeg4_play_surp_{name}.glb", mpeg4_play(fap, face=person))
                log.say(f"`mpeg4_play_surp_{name}.glb`: the same file on the registered synthetic scan {name}.")
                break
    else:
        log.say(f"Skipped .fap playback: {missing_data_hint('fap-samples')}.")


TALKING_JAMES_TEXT = "Hello, I am James. I was scanned, registered, and now I can talk."


def _speech_step(out_dir, log, *, size):
    from facereg.export.speech import lipsync_report, speech_for_face, write_speech
    from facereg.io.speech import ESPEAK_HINT, espeak_available, synthesize

    if not espeak_available():
        log.say(f"Skipped: espeak-ng is not installed ({ESPEAK_HINT}).")
        return
    speech = synthesize(TALKING_JAMES_TEXT)
    result = speech_for_face(out_dir / "james.registered.obj", speech, frame_rate=25.0)
    write_speech(out_dir / "talking_james.mp4", result, speech, size=max(64, size * 2 // 3 // 4 * 4))
    report = lipsync_report(result, speech, frame_rate=25.0)
    log.results["talking_james"] = report
    log.say(f"`talking_james.mp4`: registered james says \"{TALKING_JAMES_TEXT}\" ({speech.duration_s:.1f} s, "
            f"espeak-ng voice en at 160 wpm, audio track in sync); mouth opening vs audio envelope r = "
            f"{report['correlation']:.2f}, viseme centres {report['timing_centre_mean_abs_ms']:.0f} ms from the "
            "phoneme centres on average.")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument("--subjects", type=int, default=3)
    args = parser.parse_args(argv)
    try:
        run_demo(args.out, subjects=args.subjects)
    except FaceRegError as exc:
        console.print(f"error: {exc}", soft_wrap=True, markup=False, highlight=False)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
