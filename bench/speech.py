"""Lip sync of `facereg speak` on three sentences: mouth opening vs audio envelope, viseme vs phoneme timing.

Faces: james (raw scan + its landmarks, MPEG-4 visemes), james registered (ibug68 base, 3 levels),
an ICT-FaceKit face (MPEG-4), and the ICT model's own ARKit-named shapes as a rig GLB (ARKit mouth
shapes). For each: the coarticulated visemes and, as the peer, the step cross-fade of
``facereg mpeg4 visemes`` (each viseme ramps in over 60 ms at its phoneme's start). Also how far the
espeak-ng phoneme times can be trusted (pauses against the audio; library audio against the
``espeak-ng -w`` program's; which boundaries were moved back onto the audio, see
:func:`facereg.io.speech.closures_to_stops` and :func:`~facereg.io.speech.nasal_releases`, with timing
errors against both those and espeak's event times, and for the ICT faces the correlation on the event
times) and what a sentence costs (synthesis, animation, MP4).
Writes bench/results/speech.json (the rig and the MP4 under $FACEREG_CACHE/bench/speech).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from facereg.export.gltf import write_glb
from facereg.export.speech import SENTENCES, lipsync_report, speech_for_face, write_speech
from facereg.io.speech import SILENCE, read_wav, synthesize
from facereg.paths import cache_dir

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results" / "speech.json"


def ict_rig(path: Path) -> Path:
    """The ICT model's neutral (face + head/neck) with its 53 ARKit-named expression shapes as a GLB."""
    from facereg.models.ict import load_ict

    if path.is_file():
        return path
    model = load_ict()
    parts = ["face", "head_neck"]
    kept = model.part_vertex_index(parts)
    mesh = model.instance_mesh(None, None, parts=parts)
    names = model.config_expression_names
    targets = {name: np.asarray(model.expression_deltas[model.expression_index(name)], np.float64)[kept]
               for name in names}
    write_glb(path, vertices=mesh.vertices, faces=mesh.faces, morph_targets=targets, name="ict_rig")
    return path


def espeak_checks() -> dict:
    """Pause RMS against vowel RMS in espeak's own audio, and the library's audio against the program's
    (``espeak-ng -w``, which pads a final pause), after other sentences were spoken."""
    rows = []
    for text in SENTENCES:
        speech = synthesize(text)
        samples = speech.audio.astype(np.float64)

        def rms(p):
            part = samples[int(p.start_s * speech.sample_rate): int(p.end_s * speech.sample_rate)]
            return float(np.sqrt(np.mean(part ** 2))) if len(part) else 0.0

        inner = speech.phonemes[1:-1]
        pauses = [rms(p) for p in inner if p.phoneme == SILENCE]
        vowels = [rms(p) for p in inner if p.phoneme[0] in "aeiouAEIOUV03@"]
        with tempfile.TemporaryDirectory() as folder:
            wav = Path(folder) / "cli.wav"
            subprocess.run(["espeak-ng", "-v", "en", "-s", "160", "-w", str(wav), text], check=True)
            cli, _ = read_wav(wav)
        def sounding_s(x):     # time of the last audible sample (the program pads a final pause)
            return float(np.flatnonzero(np.abs(x) > 1e-3)[-1] / speech.sample_rate)

        rows.append({"text": text, "phonemes": len(speech.phonemes), "duration_s": speech.duration_s,
                     "pause_rms_over_vowel_rms": (float(np.mean(pauses) / np.mean(vowels)) if pauses else None),
                     "library_minus_program_sounding_ms": 1000 * (sounding_s(speech.audio) - sounding_s(cli)),
                     "library_equals_program_audio": bool(len(cli) >= len(speech.audio) and np.array_equal(
                         np.round(cli[:len(speech.audio)] * 32768), np.round(speech.audio * 32768))),
                     "program_trailing_silence_s": (len(cli) - len(speech.audio)) / speech.sample_rate})
    return {"sentences": rows}


ABLATION_FACES = ("ict (MPEG-4)", "ict_rig (ARKit GLB)")


def timing_against_events(speech, events, coarticulation: bool) -> dict:
    """Viseme timing errors of the animation built on `speech` against espeak's event times."""
    from facereg.mpeg4.speech import phoneme_visemes, step_viseme_weights, viseme_timing_errors, viseme_weights

    fine = np.arange(0.0, speech.phonemes[-1].end_s, 0.001)
    visemes = phoneme_visemes(speech.phonemes, alphabet=speech.alphabet)
    blend = viseme_weights if coarticulation else step_viseme_weights
    errors = viseme_timing_errors(events.phonemes, blend(speech.phonemes, fine, visemes=visemes), fine,
                                  visemes=visemes)
    return {"timing_centre_vs_espeak_events_mean_abs_ms": float(np.abs(errors.centre_ms).mean()),
            "timing_onset_vs_espeak_events_mean_abs_ms": float(np.abs(errors.onset_ms).mean())}


def boundary_moves(speech, events) -> list:
    """Phoneme starts moved off espeak's event times (closures, nasal releases), in ms."""
    return [{"phoneme": new.phoneme, "event_s": old.start_s, "moved_ms": 1000 * (new.start_s - old.start_s)}
            for new, old in zip(speech.phonemes, events.phonemes) if abs(new.start_s - old.start_s) > 1e-9]


def main() -> None:
    out = cache_dir() / "bench" / "speech"
    out.mkdir(parents=True, exist_ok=True)
    from facereg.mpeg4.face import ict_face, load_face

    faces = {}
    james = SHARED / "menpo3d-sample" / "james.obj"
    if james.is_file():
        faces["james_scan (MPEG-4)"] = load_face(james)
        try:
            from facereg.io import load_mesh
            from facereg.io.landmarks import read_landmarks
            from facereg.mpeg4.face import face_from_mesh
            from facereg.registration.subdivide import register

            scan = load_mesh(james)
            registration = register(scan, read_landmarks(james.with_suffix(".ljson")), levels=3)
            mesh = registration.to_mesh(scan)
            faces["james_registered (MPEG-4)"] = face_from_mesh(mesh, mesh.vertices[:68],
                                                                face_parent=registration.topology.face_parent)
        except Exception as exc:   # report, keep benchmarking the other faces
            print(f"james registered skipped: {exc.__class__.__name__}: {exc}", file=sys.stderr)
    faces["ict (MPEG-4)"] = ict_face()
    faces["ict_rig (ARKit GLB)"] = ict_rig(out / "ict_rig.glb")

    speeches = {text: synthesize(text) for text in SENTENCES}
    # espeak's own event times (a stop's closure counted in the phoneme before it, a vowel after a
    # nasal starting late): the same phonemes, so timing errors can be given against both
    event_times = {text: synthesize(text, acoustic_boundaries=False) for text in SENTENCES}
    results: dict = {"sentences": list(SENTENCES), "voice": "en", "rate_wpm": 160, "frame_rate": 25.0,
                     "envelope": "RMS in 40 ms windows, wideband", "faces": {}}
    for label, face in faces.items():
        rows = []
        for text, speech in speeches.items():
            row = {"text": text}
            for method, coarticulation in (("coarticulated", True), ("step", False)):
                start = time.perf_counter()
                result = speech_for_face(face, speech, frame_rate=25.0, coarticulation=coarticulation)
                row[method] = lipsync_report(result, speech, frame_rate=25.0)
                row[method]["animation_s"] = time.perf_counter() - start
                row[method].update(timing_against_events(speech, event_times[text], coarticulation))
            if label in ABLATION_FACES:   # the same model on espeak's event times
                raw = event_times[text]
                result = speech_for_face(face, raw, frame_rate=25.0)
                row["coarticulated_on_espeak_event_times"] = lipsync_report(result, raw, frame_rate=25.0)
            rows.append(row)
            print(f"{label:26s} {text[:40]:40s} r={row['coarticulated']['correlation']:.2f} "
                  f"(step {row['step']['correlation']:.2f}) timing "
                  f"{row['coarticulated']['timing_centre_mean_abs_ms']:.0f} ms "
                  f"(step {row['step']['timing_centre_mean_abs_ms']:.0f} ms)", flush=True)
        summary = {}
        if label in ABLATION_FACES:
            r = [row["coarticulated_on_espeak_event_times"]["correlation"] for row in rows]
            summary["coarticulated_on_espeak_event_times"] = {"correlation_mean": float(np.mean(r)),
                                                              "correlation_min": float(np.min(r))}
        for method in ("coarticulated", "step"):
            r = [row[method]["correlation"] for row in rows]
            summary[method] = {"correlation_mean": float(np.mean(r)), "correlation_min": float(np.min(r)),
                               "sentences_at_or_above_0.6": int(sum(x >= 0.6 for x in r)),
                               "timing_centre_mean_abs_ms": float(np.mean([row[method]["timing_centre_mean_abs_ms"]
                                                                           for row in rows])),
                               "timing_onset_mean_abs_ms": float(np.mean([row[method]["timing_onset_mean_abs_ms"]
                                                                          for row in rows])),
                               **{key: float(np.mean([row[method][key] for row in rows]))
                                  for key in ("timing_centre_vs_espeak_events_mean_abs_ms",
                                              "timing_onset_vs_espeak_events_mean_abs_ms")}}
        summary["correlation_ratio_coarticulated_over_step"] = (summary["coarticulated"]["correlation_mean"]
                                                                / summary["step"]["correlation_mean"])
        results["faces"][label] = {"sentences": rows, "summary": summary}
        print(f"{label:26s} mean r {summary['coarticulated']['correlation_mean']:.2f} (min "
              f"{summary['coarticulated']['correlation_min']:.2f}), step {summary['step']['correlation_mean']:.2f}: "
              f"x{summary['correlation_ratio_coarticulated_over_step']:.2f}", flush=True)

    # cost of one sentence end to end on the registered (else raw) james: synthesis, animation, MP4
    face = faces.get("james_registered (MPEG-4)", faces.get("james_scan (MPEG-4)", faces["ict (MPEG-4)"]))
    text = SENTENCES[2]
    start = time.perf_counter()
    speech = synthesize(text)
    synthesis = time.perf_counter() - start
    result = speech_for_face(face, speech)
    animation = time.perf_counter() - start - synthesis
    write_speech(out / "sentence.mp4", result, speech, size=256)
    video = time.perf_counter() - start - synthesis - animation
    results["cost_one_sentence"] = {"text": text, "audio_s": speech.duration_s, "synthesis_s": synthesis,
                                    "animation_s": animation, "mp4_256px_s": video,
                                    "synthesis_x_realtime": speech.duration_s / synthesis,
                                    "note": "wall clock on a 2-core machine shared with other jobs"}
    results["espeak"] = espeak_checks()
    results["espeak"]["boundaries_moved"] = {text: boundary_moves(speeches[text], event_times[text])
                                             for text in SENTENCES}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    print(f"cost: synthesis {synthesis:.2f} s ({speech.duration_s / synthesis:.0f}x real time), animation "
          f"{animation:.2f} s, MP4 {video:.1f} s for {speech.duration_s:.1f} s of speech; wrote {RESULTS}")


if __name__ == "__main__":
    main()
