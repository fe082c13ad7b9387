"""`facereg speak`: a rig GLB or a registered face speaking; MP4 with its audio track, GLB + WAV."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

from facereg.cli import app
from facereg.export.gltf import read_glb_morphs, write_glb
from facereg.export.speech import ffmpeg_exe
from facereg.io.speech import espeak_available, read_wav, write_wav
from test_gltf import http_root  # noqa: F401  (the three.js page server fixture)

runner = CliRunner()
needs_espeak = pytest.mark.skipif(not espeak_available(),
                                  reason="needs espeak-ng (Debian package): run tools/install_speech_deps.sh")

PHONES = "start,end,phone\n0.0,0.15,sil\n0.15,0.25,B\n0.25,0.55,AA1\n0.55,0.65,M\n0.65,0.9,UW1\n0.9,1.2,sp\n"


def _grid(n=12):
    """A flat 120 x 120 mm face-sized grid, mouth slit at y = 0."""
    x, y = np.meshgrid(np.linspace(-60, 60, n), np.linspace(-60, 60, n))
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    quads = np.array([[r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c]
                      for r in range(n - 1) for c in range(n - 1)])
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return vertices, faces


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A tiny ARKit rig: jawOpen lowers the lower half, mouthLowerDown/UpperUp move the lip rows,
    mouthPucker pulls to the middle, and an eye shape speech must leave alone."""
    vertices, faces = _grid()
    n = len(vertices)
    y = vertices[:, 1]
    lower_lip = np.isclose(y, -60 + 120 / 11 * 5)
    upper_lip = np.isclose(y, -60 + 120 / 11 * 6)

    def move(mask, dy=0.0, dx=0.0):
        delta = np.zeros((n, 3))
        delta[mask, 1] = dy
        delta[mask, 0] = dx
        return delta

    targets = {"eyeBlink_L": move(y > 40, dy=-3.0), "jawOpen": move(y < 0, dy=-12.0) + move(lower_lip, dy=-3.0),
               "mouthLowerDown_L": move(lower_lip & (vertices[:, 0] > 0), dy=-4.0),
               "mouthLowerDown_R": move(lower_lip & (vertices[:, 0] < 0), dy=-4.0),
               "mouthUpperUp_L": move(upper_lip & (vertices[:, 0] > 0), dy=3.0),
               "mouthUpperUp_R": move(upper_lip & (vertices[:, 0] < 0), dy=3.0),
               "mouthPucker": move(np.abs(y) < 15, dx=0.0) + np.column_stack(
                   [-0.2 * vertices[:, 0] * (np.abs(y) < 15), np.zeros(n), np.zeros(n)])}
    path = tmp_path_factory.mktemp("rig") / "rig.glb"
    write_glb(path, vertices=vertices, faces=faces, morph_targets=targets)
    return path


@pytest.fixture(scope="module")
def aligned(tmp_path_factory):
    """Hand-written timed phonemes and a WAV of the same length (tones in the vowels)."""
    folder = tmp_path_factory.mktemp("aligned")
    rate = 16000
    t = np.arange(int(1.2 * rate)) / rate
    loud = ((t > 0.25) & (t < 0.55)) | ((t > 0.65) & (t < 0.9))
    audio = 0.3 * np.sin(2 * np.pi * 220 * t) * loud
    write_wav(folder / "take.wav", audio, rate)
    (folder / "take.csv").write_text(PHONES)
    return folder


def _audio_of(mp4, rate=16000):
    """The MP4's audio track decoded to mono PCM (what a player hears)."""
    run = subprocess.run([ffmpeg_exe(), "-v", "error", "-i", str(mp4), "-map", "0:a:0", "-ac", "1", "-ar", str(rate),
                          "-f", "s16le", "-"], capture_output=True, check=True)
    return np.frombuffer(run.stdout, "<i2").astype(np.float64) / 32768


def _video_frames(mp4):
    import imageio_ffmpeg

    return imageio_ffmpeg.count_frames_and_secs(str(mp4))


def test_glb_from_timed_phonemes_keeps_the_rig_and_writes_the_wav(rig, aligned, tmp_path):
    out = tmp_path / "bob.glb"
    result = runner.invoke(app, ["speak", "--face", str(rig), "--phonemes", str(aligned / "take.csv"),
                                 "--audio", str(aligned / "take.wav"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    glb = read_glb_morphs(out)
    names = glb.target_names
    assert names == read_glb_morphs(rig).target_names      # every rig target kept, in order
    assert glb.times_s[0] == 0 and glb.times_s[-1] >= 1.2 - 1e-6
    assert np.all(glb.weights[:, names.index("eyeBlink_L")] == 0)
    jaw = glb.weights[:, names.index("jawOpen")]
    at = lambda s: jaw[int(round(s * 25))]                 # noqa: E731
    assert at(0.4) > 0.5 and at(0.6) < 0.5 * at(0.4) and at(0.0) < 0.05     # open on AA, closed on M and at rest
    pucker = glb.weights[:, names.index("mouthPucker")]
    assert pucker[int(0.78 * 25)] > 0.5                    # UW rounds the lips
    wav, rate = read_wav(out.with_suffix(".wav"))
    assert abs(len(wav) / rate - 1.2) < 1e-3


def test_speak_glb_is_validator_clean(rig, aligned, tmp_path):
    from test_gltf import validate

    out = tmp_path / "bob.glb"
    result = runner.invoke(app, ["speak", "--face", str(rig), "--phonemes", str(aligned / "take.csv"),
                                 "--audio", str(aligned / "take.wav"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    report = validate(out)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"][:5]


@pytest.mark.browser
def test_threejs_plays_the_speech_glb_with_moving_mouth_shapes(rig, aligned, http_root):
    from test_gltf import CHROMIUM, _node

    base_url, folder = http_root
    out = folder / "bob.glb"
    result = runner.invoke(app, ["speak", "--face", str(rig), "--phonemes", str(aligned / "take.csv"),
                                 "--audio", str(aligned / "take.wav"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    page = _node("run_three.cjs", f"{base_url}/harness/morph_page.html?glb=/data/bob.glb&seconds=1.2",
                 str(CHROMIUM))[0]
    assert page["ok"], page["errors"] + page["console"]
    names = page["morphTargetNames"]
    assert names == read_glb_morphs(rig).target_names and page["animationCount"] == 1
    samples = page["samples"]
    weights = np.array([s["weights"] for s in samples])
    jaw = names.index("jawOpen")
    assert np.ptp(weights[:, jaw]) > 0.01                               # the jaw moves while it plays
    assert np.all(weights[:, names.index("eyeBlink_L")] == 0)
    # and three.js plays what the file holds, at the times its mixer reported (load-proof: no timing)
    glb = read_glb_morphs(out)
    played = np.array([s["time"] for s in samples])
    assert np.allclose(weights[:, jaw], np.interp(played, glb.times_s, glb.weights[:, jaw]), atol=1e-3)


def test_mp4_carries_the_audio_in_sync(rig, aligned, tmp_path):
    out = tmp_path / "bob.mp4"
    result = runner.invoke(app, ["speak", "--face", str(rig), "--phonemes", str(aligned / "take.csv"),
                                 "--audio", str(aligned / "take.wav"), "-o", str(out), "--size", "64"])
    assert result.exit_code == 0, result.output
    heard = _audio_of(out)
    source, _ = read_wav(aligned / "take.wav")
    assert abs(len(heard) / 16000 - 1.2) < 0.03            # the audio stream lasts as long as the WAV
    frames, seconds = _video_frames(out)
    assert frames == 31 and abs(seconds - 1.24) < 0.05     # frames 0 .. 1.2 s at 25 fps
    # sync: the decoded track lines up with the WAV (AAC priming removed): best lag within 5 ms
    n = min(len(heard), len(source))
    lags = np.arange(-160, 161)
    score = [np.dot(heard[max(0, k):n + min(0, k)], source[max(0, -k):n - max(0, k)]) for k in lags]
    assert abs(lags[int(np.argmax(score))]) <= 80


@needs_espeak
def test_speak_text_with_espeak_to_mp4(rig, tmp_path):
    out = tmp_path / "hello.mp4"
    result = runner.invoke(app, ["speak", "Hello, I am a rig.", "--face", str(rig), "-o", str(out), "--size", "48",
                                 "--rate", "200"])
    assert result.exit_code == 0, result.output
    heard = _audio_of(out)
    frames, _ = _video_frames(out)
    assert abs(frames / 25 - len(heard) / 16000) < 0.1     # video and sound of the same length


@pytest.mark.parametrize("argv, message", [
    (["--phonemes", "{csv}", "-o", "{out}.glb"], "error: --phonemes needs --audio WAV"),
    (["--audio", "{wav}", "-o", "{out}.glb"], "error: --audio needs --phonemes FILE"),
    (["-o", "{out}.gif"], "error: {out}.gif: unsupported output '.gif'; use .mp4 or .glb"),
    (["hi", "--phonemes", "{csv}", "--audio", "{wav}", "-o", "{out}.glb"], "error: give TEXT or --phonemes"),
    (["--phonemes", "{bad}", "--audio", "{wav}", "-o", "{out}.glb"], "error: {bad}: unknown arpabet phoneme"),
    (["--phonemes", "{wav}", "--audio", "{wav}", "-o", "{out}.glb"], "error: {wav}: "),
])
def test_bad_input_is_one_line_exit_2(rig, aligned, tmp_path, argv, message):
    bad = tmp_path / "bad.csv"
    bad.write_text("start,end,phone\n0,0.1,B\n0.1,0.3,AA1\n0.3,0.4,XX1\n")
    values = {"csv": aligned / "take.csv", "wav": aligned / "take.wav", "out": tmp_path / "o", "bad": bad}
    argv = [a.format(**values) for a in argv]
    result = runner.invoke(app, ["speak", "--face", str(rig), *argv])
    assert result.exit_code == 2, result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(message.format(**values)), lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_the_wav_beside_the_glb_never_replaces_the_input_recording(rig, aligned, tmp_path):
    take = tmp_path / "take.wav"
    take.write_bytes((aligned / "take.wav").read_bytes())
    before = take.read_bytes()
    result = runner.invoke(app, ["speak", "--face", str(rig), "--phonemes", str(aligned / "take.csv"),
                                 "--audio", str(take), "-o", str(tmp_path / "take.glb")])
    assert result.exit_code == 2 and result.stderr.startswith(f"error: {take}: is an input of this command")
    assert take.read_bytes() == before and not (tmp_path / "take.glb").exists()


def test_a_glb_without_arkit_shapes_is_refused(aligned, tmp_path):
    vertices, faces = _grid(4)
    plain = tmp_path / "plain.glb"
    write_glb(plain, vertices=vertices, faces=faces, morph_targets={"smile": np.ones_like(vertices)})
    result = runner.invoke(app, ["speak", "--face", str(plain), "--phonemes", str(aligned / "take.csv"),
                                 "--audio", str(aligned / "take.wav"), "-o", str(tmp_path / "o.glb")])
    assert result.exit_code == 2
    assert result.stderr.strip() == (f"error: {plain}: no ARKit jawOpen morph target among 1 targets; give a rig "
                                     "with ARKit's names (facereg rig) or a registered OBJ")


def test_registered_face_path_plays_mpeg4_visemes_with_the_wav_beside(menpo_dir, aligned, tmp_path):
    """A face mesh with its landmarks beside it (james + james.ljson) speaks through the MPEG-4 visemes."""
    out = tmp_path / "james.glb"
    result = runner.invoke(app, ["speak", "--face", str(menpo_dir / "james.obj"), "--phonemes",
                                 str(aligned / "take.csv"), "--audio", str(aligned / "take.wav"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    glb = read_glb_morphs(out)
    assert out.with_suffix(".wav").is_file()
    lip = np.abs(glb.weights[:, glb.target_names.index("FAP_52_raise_b_midlip_o")])   # lower lip down / up
    assert lip[int(0.4 * 25)] > 0.8 and lip[int(0.6 * 25)] < 0.4 * lip[int(0.4 * 25)]   # AA open, M closed
    jaw = [name for name in glb.target_names if name.startswith("FAP_03_open_jaw")]
    assert jaw and glb.weights[int(0.4 * 25), glb.target_names.index(jaw[-1])] > 0


@needs_espeak
def test_lipsync_coarticulation_follows_the_audio_better_than_the_step_cross_fade(menpo_dir):
    from facereg.export.speech import evaluate_lipsync

    report = evaluate_lipsync(menpo_dir / "james.obj")
    ours, step = report["summary"]["coarticulated"], report["summary"]["step"]
    assert ours["correlation_mean"] > 0.55 and ours["correlation_mean"] > 1.5 * step["correlation_mean"]
    assert ours["timing_centre_mean_abs_ms"] < 20 < step["timing_centre_mean_abs_ms"]


def test_rig_lip_opening_is_the_gap_across_the_midline(tmp_path, aligned):
    """evaluate lipsync measures a rig's lips where they face each other: a smile that lifts the
    mouth corner (where mouthUpperUp_L moves the lip most) opens nothing; mouthClose pressing
    the lower lip up past the upper one counts as less than closed."""
    from facereg.export.speech import load_speech, speech_for_face

    vertices, faces = _grid(13)                           # a column of vertices on the midline x = 0
    n = len(vertices)
    x, y = vertices[:, 0], vertices[:, 1]
    lower_lip, upper_lip = np.isclose(y, -10.0), np.isclose(y, 0.0)     # rows 10 mm apart

    def lift(mask, dy):
        delta = np.zeros((n, 3))
        delta[:, 1] = np.where(mask, dy, 0.0)
        return delta

    side = np.clip(1 - np.abs(x - 30) / 30, 0, None)       # left half, strongest at x = 30 mm
    targets = {"jawOpen": lift(y < -5, -10.0),
               "mouthClose": lift(lower_lip, 20.0),
               "mouthLowerDown_L": lift(lower_lip & (x >= 0), -2.0),
               "mouthLowerDown_R": lift(lower_lip & (x <= 0), -2.0),
               "mouthUpperUp_L": lift(upper_lip, 3.0 * side), "mouthUpperUp_R": lift(upper_lip, 3.0 * side[::-1]),
               "mouthSmile_L": lift(lower_lip | upper_lip, 8.0 * side)}
    path = tmp_path / "rig.glb"
    write_glb(path, vertices=vertices, faces=faces, morph_targets=targets)
    phones = tmp_path / "bob_me.csv"                      # "Bob, me": IY smiles
    phones.write_text("start,end,phone\n0.0,0.15,sil\n0.15,0.25,B\n0.25,0.55,AA1\n0.55,0.65,M\n0.65,0.9,IY1\n"
                      "0.9,1.2,sp\n")
    speech = load_speech(None, phonemes_path=phones, audio_path=aligned / "take.wav")
    result = speech_for_face(path, speech)
    names = list(targets)
    weights = result.animation.weights
    mid_low = np.flatnonzero(lower_lip & np.isclose(x, 0))[0]
    mid_up = np.flatnonzero(upper_lip & np.isclose(x, 0))[0]
    stacked = np.stack([targets[name] for name in names])
    truth = weights @ (stacked[:, mid_up, 1] - stacked[:, mid_low, 1])
    assert np.abs(weights[:, names.index("mouthSmile_L")]).max() > 0.05   # the take does smile
    assert np.allclose(result.opening_mm, truth, atol=1e-6)
    assert result.opening_mm.min() < 0 < result.opening_mm.max()


def test_recording_after_the_last_phone_is_rest_not_the_last_phone(rig, aligned, tmp_path):
    """Aligners' CSVs leave the trailing silence out; the mouth must rest there."""
    phones = tmp_path / "no_trailing_sp.csv"
    phones.write_text("start,end,phone\n0.15,0.25,B\n0.25,0.55,AA1\n0.55,0.65,M\n0.65,0.8,AA1\n")
    out = tmp_path / "bob.glb"
    result = runner.invoke(app, ["speak", "--face", str(rig), "--phonemes", str(phones),
                                 "--audio", str(aligned / "take.wav"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    glb = read_glb_morphs(out)
    jaw = glb.weights[:, glb.target_names.index("jawOpen")]
    assert jaw[int(0.7 * 25)] > 0.5 and jaw[-1] < 0.02      # open on the last AA, at rest 0.4 s later
