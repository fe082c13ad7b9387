"""`facereg speak`: a face (registered OBJ or ARKit rig GLB) speaking text or timed phonemes.

* :func:`load_speech` - espeak-ng synthesis of a text, or timed phonemes from a file with its WAV;
* :func:`speech_for_face` - the animation: MPEG-4 visemes on a registered face
  (:func:`facereg.mpeg4.speech.speech_animation`), or ARKit mouth shapes on a rig's own morph
  targets (:func:`facereg.mpeg4.speech.arkit_weights`), both with coarticulation;
* :func:`write_speech` - .mp4 (rendered frames, the audio muxed in as AAC with the ffmpeg binary of
  imageio-ffmpeg, both starting at 0 s) or .glb (morph targets + animation) with the WAV beside it;
* :func:`evaluate_lipsync` - mouth opening against the audio envelope, viseme against phoneme times.

Rig GLBs are read by their morph target names (``mesh.extras.targetNames``); every target of the rig is
kept in the output GLB, the ones speech does not use stay at weight 0.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
from numpy.typing import NDArray

from facereg.errors import FaceRegError, InputFileError
from facereg.io.speech import SILENCE, Speech, TimedPhoneme, read_phonemes, read_wav, synthesize, write_wav
from facereg.mpeg4 import speech as visemes_mod
from facereg.mpeg4.speech import (arkit_columns, arkit_weights, audio_envelope, frame_times, group_weights,
                                  lipsync_correlation, phoneme_visemes, step_viseme_weights, viseme_timing_errors,
                                  viseme_weights)

#: Three sentences for the lip-sync check (open and closed vowels, bilabials, rounding).
SENTENCES = (
    "The quick brown fox jumps over the lazy dog.",
    "Bob and Mary bought a map of Paris in June.",
    "Please open the window, it is far too warm in here.",
)


def load_speech(text: str | None, *, voice: str = "en", rate_wpm: int = 160, phonemes_path: Path | str | None = None,
                audio_path: Path | str | None = None) -> Speech:
    """Audio and timed phonemes: from espeak-ng for `text`, or from `phonemes_path` with `audio_path`."""
    if phonemes_path is None:
        if audio_path is not None:
            raise FaceRegError("--audio needs --phonemes FILE (the timed phonemes of that audio)")
        return synthesize(text or "", voice=voice, rate_wpm=rate_wpm)
    if audio_path is None:
        raise FaceRegError("--phonemes needs --audio WAV (the recording the phonemes were aligned to)")
    phonemes = read_phonemes(phonemes_path)
    audio, rate = read_wav(audio_path)
    duration = len(audio) / rate
    if phonemes[-1].end_s > duration + 0.5:
        raise InputFileError(f"the phonemes end at {phonemes[-1].end_s:.2f} s but {Path(audio_path).name} lasts "
                             f"{duration:.2f} s; give the audio they were aligned to", path=phonemes_path)
    phoneme_visemes(phonemes, source=str(phonemes_path))   # unknown symbols fail here, naming the file
    if phonemes[-1].end_s < duration:
        # aligners' CSVs leave the silence after the last phone out: the mouth rests there, it does
        # not hold the last phone's shape to the end of the recording
        phonemes = [*phonemes, TimedPhoneme(SILENCE, phonemes[-1].end_s, duration)]
    return Speech(audio, rate, phonemes, "auto")


class RigSpeech(NamedTuple):
    """A rig's morph targets with animated weights (what the GLB stores; ``frames()`` for a video)."""

    name: str
    vertices: NDArray[np.float64]       # (n, 3) mm
    faces: NDArray[np.int64]
    targets: dict                       # name -> (n, 3) mm, all of the rig's targets in its order
    times_s: NDArray[np.float64]
    weights: NDArray[np.float64]        # (f, k)
    frame_rate: float
    texture: dict
    unsupported: tuple = ()

    @property
    def frame_count(self) -> int:
        return len(self.times_s)

    def frames(self) -> NDArray[np.float64]:
        """(f, n, 3) vertices per frame."""
        from facereg.animation import frames_from_weights

        return frames_from_weights(self.vertices, np.stack(list(self.targets.values())), self.weights)


class FaceSpeech(NamedTuple):
    animation: object                   # Mpeg4Animation or RigSpeech
    viseme_weights: dict                 # {"opening", "shape"}: (f, 15) at the animation's frame times
    opening_mm: NDArray[np.float64]     # (f,) mouth opening per frame, mm (0 = neutral)
    kind: str                           # "mpeg4" or "arkit"
    coarticulated: bool = True          # False: the step cross-fade peer


def _read_rig(path: Path):
    from facereg.export.gltf import read_glb_morphs

    rig = read_glb_morphs(path)
    if not rig.target_names:
        raise InputFileError("the GLB has no morph targets; give a rig made by facereg rig (ARKit names) "
                             "or a registered OBJ", path=path)
    return rig


def _rig_lip_points(names: Sequence[str], vertices: NDArray, displacements: NDArray
                    ) -> tuple[int, int | None, NDArray]:
    """Vertices standing for the lower and upper lip of a rig, and the direction the mouth opens in.

    The lower lip: the vertex mouthLowerDown moves most (else jawOpen); the opening direction: where
    jawOpen (else mouthLowerDown) moves that vertex. The upper lip: the rest vertex nearest to the
    lower one, above it along the opening direction, that jawOpen moves less than a quarter as far
    (across the mouth, not beside it on the lower lip; a vertex off the midline, like the one
    mouthUpperUp_L moves most, would turn a smile into "opening"). None when no vertex qualifies.
    """
    columns = arkit_columns(names)

    def most_moved(shapes):
        rows = [columns[s] for s in shapes if s in columns]
        if not rows:
            return None
        motion = np.linalg.norm(displacements[rows].sum(axis=0), axis=1)
        return int(np.argmax(motion)) if motion.max() > 0 else None

    lower = most_moved(("mouthLowerDown_L", "mouthLowerDown_R"))
    lower = most_moved(("jawOpen",)) if lower is None else lower
    jaw = displacements[columns["jawOpen"]]
    down = jaw[lower] if np.linalg.norm(jaw[lower]) > 0 else displacements[
        [columns[s] for s in ("mouthLowerDown_L", "mouthLowerDown_R") if s in columns]].sum(axis=0)[lower]
    down = down / np.linalg.norm(down)
    offset = vertices - vertices[lower]
    candidate = (offset @ -down > 0) & (np.linalg.norm(jaw, axis=1) < 0.25 * np.linalg.norm(jaw[lower]))
    if not candidate.any():
        return lower, None, down
    distance = np.where(candidate, np.linalg.norm(offset, axis=1), np.inf)
    return lower, int(np.argmin(distance)), down


def speech_for_face(face_path, speech: Speech, *, frame_rate: float = 25.0, landmarks_path=None,
                    coarticulation: bool = True, intensity: float = 1.0) -> FaceSpeech:
    """The animation of a face speaking `speech`: MPEG-4 visemes on a registered mesh (a path, or an
    :class:`~facereg.mpeg4.face.Mpeg4Face`), ARKit mouth shapes on a rig .glb. Frames at k / frame_rate
    from 0 to the end of the audio."""
    from facereg.mpeg4.face import Mpeg4Face, load_face

    given_face = face_path if isinstance(face_path, Mpeg4Face) else None
    face_path = Path("face.obj") if given_face is not None else Path(face_path)
    duration = max(speech.duration_s, speech.phonemes[-1].end_s)
    times = frame_times(duration, frame_rate)
    alphabet = speech.alphabet
    visemes = phoneme_visemes(speech.phonemes, alphabet=alphabet)
    weights = group_weights(speech.phonemes, times, visemes=visemes, coarticulation=coarticulation)
    if face_path.suffix.lower() == ".glb":
        rig = _read_rig(face_path)
        morph = arkit_weights(weights, rig.target_names, intensity=intensity, source=str(face_path))
        texture = ({"uv": rig.uv, "texture": rig.texture} if rig.uv is not None and rig.texture is not None else {})
        targets = dict(zip(rig.target_names, rig.displacements))
        animation = RigSpeech(face_path.stem, rig.vertices, rig.faces, targets, times, morph, float(frame_rate),
                              texture)
        lower, upper, down = _rig_lip_points(rig.target_names, rig.vertices, rig.displacements)
        # the lip gap along the opening direction (signed: lips pressed past each other count < 0)
        low = morph @ rig.displacements[:, lower]
        up = np.zeros_like(low) if upper is None else morph @ rig.displacements[:, upper]
        opening = (low - up) @ down
        return FaceSpeech(animation, weights, opening, "arkit", coarticulation)
    from facereg.mpeg4.animate import animation as mpeg4_animation
    from facereg.mpeg4.deform import effective_faps

    face = given_face if given_face is not None else load_face(face_path, landmarks_path=landmarks_path)
    values = effective_faps(visemes_mod.viseme_fap_values(weights, intensity=visemes_mod.SPEECH_INTENSITY * intensity))
    animation = mpeg4_animation(face, values, frame_rate=frame_rate, name=face_path.stem)
    return FaceSpeech(animation, weights, _mpeg4_opening(face, animation), "mpeg4", coarticulation)


def _mpeg4_opening(face, animation) -> NDArray[np.float64]:
    """Distance of the upper and lower outer-lip midpoints (feature points 8.1, 8.2) per frame, minus rest."""
    upper, lower = face.fp_vertex["8.1"], face.fp_vertex["8.2"]
    stacked = np.stack(list(animation.targets.values()))           # (k, n, 3)
    up = animation.vertices[upper] + animation.weights @ stacked[:, upper]
    low = animation.vertices[lower] + animation.weights @ stacked[:, lower]
    gap = np.linalg.norm(up - low, axis=1)
    return gap - np.linalg.norm(animation.vertices[upper] - animation.vertices[lower])


# --- files --------------------------------------------------------------------------------------------------
def ffmpeg_exe() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def mux_audio(video: Path, wav: Path, out: Path) -> Path:
    """Copy the video stream of `video` and encode `wav` as AAC into `out` (.mp4), both from 0 s."""
    command = [ffmpeg_exe(), "-y", "-v", "error", "-i", str(video), "-i", str(wav), "-map", "0:v:0", "-map",
               "1:a:0", "-c:v", "copy", "-c:a", "aac", "-b:a", "128k", "-movflags", "+faststart", str(out)]
    run = subprocess.run(command, capture_output=True, text=True)
    if run.returncode != 0:
        message = " ".join(run.stderr.split())[:200]
        raise FaceRegError(f"{out}: ffmpeg could not add the audio track ({message})")
    return out


def write_speech(path: Path | str, result: FaceSpeech, speech: Speech, *, size: int = 512, progress=None,
                 frame: str = "head") -> Path:
    """Write a speaking face: .mp4 with the audio track, or .glb with the WAV beside it (same stem).

    The GLB of an MPEG-4 face is written like :func:`facereg.export.animation.write_mpeg4_animation`
    (`frame` "head" or "scan"); a rig's GLB keeps the rig's frame and all its morph targets.
    """
    from facereg.export.animation import write_mpeg4_animation
    from facereg.export.gltf import write_glb
    from facereg.render.raster import render_sequence, write_video

    path = Path(path)
    suffix = path.suffix.lower()
    animation = result.animation
    if suffix == ".glb":
        if isinstance(animation, RigSpeech):
            write_glb(path, vertices=animation.vertices, faces=animation.faces, morph_targets=animation.targets,
                      animation=(animation.times_s, animation.weights), name=animation.name,
                      animation_name="speech", **animation.texture)
        else:
            write_mpeg4_animation(path, animation, frame=frame)
        write_wav(path.with_suffix(".wav"), speech.audio, speech.sample_rate)
    elif suffix == ".mp4":
        from facereg.registration.interior import frames_with_interior

        # A registered face's mouth bag, as in the GLB exports: an open mouth is not see-through.
        frames, faces, options = frames_with_interior(animation.frames(), animation.faces, dict(animation.texture))
        images = render_sequence(frames, faces, size=size, progress=progress, **options)
        silent = path.with_name(path.stem + ".video.mp4")
        wav = path.with_name(path.stem + ".audio.wav")
        try:
            write_video(silent, images, fps=animation.frame_rate)
            write_wav(wav, speech.audio, speech.sample_rate)
            mux_audio(silent, wav, path)
        finally:
            silent.unlink(missing_ok=True)
            wav.unlink(missing_ok=True)
    else:
        raise FaceRegError(f"output must be .mp4 (video with sound) or .glb (animation, WAV beside it), "
                           f"got {path.name!r}", path=path)
    return path


# --- evaluation ---------------------------------------------------------------------------------------------
def lipsync_report(result: FaceSpeech, speech: Speech, *, frame_rate: float) -> dict:
    """Correlation of the mouth opening with the audio envelope, and viseme timing errors (ms)."""
    times = result.animation.times_s
    inside = times <= speech.duration_s
    envelope = audio_envelope(speech.audio, speech.sample_rate, times)
    zero, best, lag = lipsync_correlation(result.opening_mm[inside], envelope[inside], frame_rate=frame_rate)
    fine = np.arange(0.0, speech.phonemes[-1].end_s, 0.001)
    visemes = phoneme_visemes(speech.phonemes, alphabet=speech.alphabet)
    blend = viseme_weights if result.coarticulated else step_viseme_weights
    errors = viseme_timing_errors(speech.phonemes, blend(speech.phonemes, fine, visemes=visemes), fine,
                                  visemes=visemes)
    return {"correlation": zero, "best_correlation": best, "best_lag_s": lag,
            "timing_centre_mean_abs_ms": float(np.abs(errors.centre_ms).mean()) if len(errors.centre_ms) else None,
            "timing_onset_mean_abs_ms": float(np.abs(errors.onset_ms).mean()) if len(errors.onset_ms) else None,
            "timing_checked_phonemes": len(errors.centre_ms), "duration_s": speech.duration_s,
            "frames": int(len(times)), "peak_opening_mm": float(result.opening_mm.max())}


def evaluate_lipsync(face_path: Path | str, *, sentences: Sequence[str] = SENTENCES, voice: str = "en",
                     rate_wpm: int = 160, frame_rate: float = 25.0, landmarks_path=None) -> dict:
    """Lip-sync figures of a face speaking each sentence with espeak-ng (see :func:`lipsync_report`),
    with coarticulation and, as the peer, the step cross-fade of ``facereg mpeg4 visemes``."""
    rows = []
    for text in sentences:
        speech = synthesize(text, voice=voice, rate_wpm=rate_wpm)
        row = {"text": text}
        for label, coarticulation in (("coarticulated", True), ("step", False)):
            result = speech_for_face(face_path, speech, frame_rate=frame_rate, landmarks_path=landmarks_path,
                                     coarticulation=coarticulation)
            row[label] = lipsync_report(result, speech, frame_rate=frame_rate)
        rows.append(row)
    summary = {label: {"correlation_mean": float(np.mean([r[label]["correlation"] for r in rows])),
                       "correlation_min": float(np.min([r[label]["correlation"] for r in rows])),
                       "timing_centre_mean_abs_ms": float(np.mean([r[label]["timing_centre_mean_abs_ms"]
                                                                   for r in rows])),
                       "timing_onset_mean_abs_ms": float(np.mean([r[label]["timing_onset_mean_abs_ms"]
                                                                  for r in rows]))}
               for label in ("coarticulated", "step")}
    return {"face": getattr(face_path, "name", str(face_path)), "voice": voice, "rate_wpm": rate_wpm, "frame_rate": frame_rate,
            "sentences": rows, "summary": summary}
