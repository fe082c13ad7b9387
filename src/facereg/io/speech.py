"""Speech input: timed phonemes (espeak-ng, Praat TextGrid, forced-aligner CSV) and WAV audio.

* :func:`synthesize` - text -> audio and the phonemes with their times, from one espeak-ng synthesis
  (the Debian package ``espeak-ng``, through its C library ``libespeak-ng.so.1`` with ctypes);
* :func:`read_phonemes` - a Praat TextGrid (long or short text format, UTF-8 or UTF-16) or an
  aligner's CSV/TSV (Montreal Forced Aligner ``Begin,End,Label,Type,Speaker``, or any table with
  start/end (or duration) and phone columns);
* :func:`read_wav` / :func:`write_wav` - 16-bit PCM WAV (mono; stereo is averaged on reading).

Why the library and not the ``espeak-ng`` program: ``--pho`` (MBROLA phoneme files with durations)
needs an MBROLA voice, which Debian does not ship (non-free), and ``-x``/``-X`` print phonemes
without times. The library's phoneme events carry the sample at which each phoneme starts in the
very audio it returns, so audio and phonemes cannot drift apart.

Times are in seconds from the start of the audio. Phoneme symbols are kept as the source writes
them (espeak mnemonics, ARPAbet, IPA or SAMPA); :mod:`facereg.mpeg4.speech` maps them to visemes.
"""

from __future__ import annotations

import csv
import ctypes
import ctypes.util
import io
import os
import pickle
import re
import threading
import wave
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.errors import FaceRegError, InputFileError
from facereg.io.atomic import atomic_write_bytes

ESPEAK_HINT = "install the Debian package espeak-ng (apt-get install espeak-ng)"
SILENCE = "sil"


class TimedPhoneme(NamedTuple):
    phoneme: str        # symbol as the source writes it; "sil" for silence
    start_s: float
    end_s: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


class Speech(NamedTuple):
    """Audio with its phonemes (what :func:`synthesize` returns)."""

    audio: NDArray[np.float32]          # (k,) mono samples in [-1, 1]
    sample_rate: int                    # Hz
    phonemes: list[TimedPhoneme]        # back to back from 0 s to the end of the audio
    alphabet: str                       # "espeak", "arpabet", "ipa", "sampa" or "auto"

    @property
    def duration_s(self) -> float:
        return len(self.audio) / self.sample_rate


# --- WAV --------------------------------------------------------------------------------------------------
def write_wav(path: Path | str, audio: ArrayLike, sample_rate: int) -> Path:
    """Write (k,) samples in [-1, 1] as a 16-bit mono PCM WAV, atomically."""
    samples = np.clip(np.asarray(audio, dtype=np.float64).ravel(), -1.0, 1.0)
    buffer = io.BytesIO()
    with wave.open(buffer, "wb") as out:
        out.setnchannels(1)
        out.setsampwidth(2)
        out.setframerate(int(sample_rate))
        out.writeframes(np.round(samples * 32767).astype("<i2").tobytes())
    atomic_write_bytes(path, buffer.getvalue())
    return Path(path)


def read_wav(path: Path | str) -> tuple[NDArray[np.float32], int]:
    """(k,) mono samples in [-1, 1] and the sample rate of an 8/16/24/32-bit PCM WAV."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError("audio file not found", path=path)
    try:
        with wave.open(str(path), "rb") as source:
            channels, width, rate = source.getnchannels(), source.getsampwidth(), source.getframerate()
            raw = source.readframes(source.getnframes())
    except (wave.Error, EOFError) as exc:
        raise InputFileError(f"not a PCM WAV file ({exc}); convert it, e.g. "
                             "ffmpeg -i IN -ac 1 -c:a pcm_s16le OUT.wav", path=path) from None
    if width == 1:
        samples = (np.frombuffer(raw, np.uint8).astype(np.float32) - 128.0) / 128.0
    elif width == 2:
        samples = np.frombuffer(raw, "<i2").astype(np.float32) / 32768.0
    elif width == 3:
        bytes3 = np.frombuffer(raw, np.uint8).reshape(-1, 3).astype(np.int32)
        value = bytes3[:, 0] | (bytes3[:, 1] << 8) | (bytes3[:, 2] << 16)
        samples = (np.where(value >= 1 << 23, value - (1 << 24), value) / float(1 << 23)).astype(np.float32)
    else:
        samples = np.frombuffer(raw, "<i4").astype(np.float32) / float(1 << 31)
    samples = samples[: len(samples) // channels * channels].reshape(-1, channels).mean(axis=1)
    if len(samples) == 0 or rate <= 0:
        raise InputFileError("the WAV file holds no audio", path=path)
    return samples.astype(np.float32), int(rate)


# --- espeak-ng ---------------------------------------------------------------------------------------------
class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    """``espeak_EVENT`` of speak_lib.h (stable since espeak 1.48)."""

    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
                ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", _EventId)]


_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))
_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INITIALIZE_PHONEME_EVENTS = 0x0001
_EVENT_LIST_TERMINATED, _EVENT_PHONEME = 0, 7
_POS_CHARACTER, _CHARS_UTF8 = 1, 1
_RATE = 1
_LOCK = threading.Lock()
_STATE: dict = {}


def espeak_library() -> ctypes.CDLL | None:
    """The espeak-ng C library (installed with the ``espeak-ng`` package), or None when absent."""
    for name in (ctypes.util.find_library("espeak-ng"), "libespeak-ng.so.1", "libespeak-ng.so"):
        if name:
            try:
                return ctypes.CDLL(name)
            except OSError:
                continue
    return None


def espeak_available() -> bool:
    return espeak_library() is not None


def _engine():
    if "lib" not in _STATE:
        lib = espeak_library()
        if lib is None:
            raise FaceRegError(f"espeak-ng is not installed; {ESPEAK_HINT}, or give timed phonemes with "
                               "--phonemes FILE --audio WAV")
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int, ctypes.c_uint,
                                     ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p]
        rate = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, None, _INITIALIZE_PHONEME_EVENTS)
        if rate <= 0:
            raise FaceRegError(f"espeak-ng could not start (its data folder is missing?); {ESPEAK_HINT}")
        chunks: list = []
        events: list = []

        def collect(wav, count, event_list):
            if count > 0 and wav:
                chunks.append(np.ctypeslib.as_array(wav, shape=(count,)).copy())
            i = 0
            while event_list[i].type != _EVENT_LIST_TERMINATED:
                event = event_list[i]
                if event.type == _EVENT_PHONEME:
                    events.append((event.id.string.decode("ascii", "replace"), event.sample, event.audio_position))
                i += 1
            return 0

        callback = _CALLBACK(collect)
        lib.espeak_SetSynthCallback(callback)
        _STATE.update(lib=lib, rate=rate, chunks=chunks, events=events, callback=callback)
    return _STATE


def synthesize(text: str, *, voice: str = "en", rate_wpm: int = 160, acoustic_boundaries: bool = True) -> Speech:
    """Speak `text` with espeak-ng: the audio and its phonemes (espeak's mnemonics) with times.

    Parameters
    ----------
    text : str
        Plain text (no SSML).
    voice : str
        An espeak-ng voice name (``espeak-ng --voices``): "en", "en-us", "de", ...
    rate_wpm : int
        Speaking rate in words per minute (80..450).
    acoustic_boundaries : bool
        Move boundaries espeak reports off its own audio back onto it: a stop's silent closure
        to the stop (:func:`closures_to_stops`), a vowel's start after a nasal to the nasal's
        release (:func:`nasal_releases`). False keeps espeak's event times.

    Returns
    -------
    Speech
        Mono float audio at espeak's rate (22,050 Hz) and phonemes back to back; each starts at the
        sample espeak reports for it (but see `acoustic_boundaries`), pauses are ``sil``. The audio
        is the one ``espeak-ng -w`` writes (without its final pause): every synthesis runs in a
        forked child that starts espeak afresh, because espeak carries its voice source's state
        from one utterance to the next (a text spoken after another came out up to 33 ms longer)
        and cannot be restarted in one process.
    """
    if not text or not text.strip():
        raise FaceRegError("no text to speak; give a sentence, or --phonemes FILE --audio WAV")
    if not 80 <= int(rate_wpm) <= 450:
        raise FaceRegError(f"--rate: {rate_wpm} words per minute is outside 80..450")
    if espeak_library() is None:
        _engine()    # raises the one-line "not installed" error
    if hasattr(os, "fork"):
        audio16, sample_rate, events = _in_child(text, voice, int(rate_wpm))
    else:
        audio16, sample_rate, events = _synthesize_here(text, voice, int(rate_wpm))
    audio = audio16.astype(np.float32) / 32768.0
    if len(audio) == 0 or not events:
        raise FaceRegError(f"espeak-ng produced no speech for {text[:40]!r}")
    phonemes = _espeak_phonemes(events, len(audio), sample_rate)
    if acoustic_boundaries:
        phonemes = nasal_releases(closures_to_stops(phonemes, audio16, sample_rate), audio, sample_rate)
    return Speech(audio, sample_rate, phonemes, "espeak")


def _synthesize_here(text: str, voice: str, rate_wpm: int) -> tuple[NDArray[np.int16], int, list]:
    with _LOCK:
        state = _engine()
        lib = state["lib"]
        if lib.espeak_SetVoiceByName(voice.encode("utf-8")) != 0:
            raise FaceRegError(f"--voice: espeak-ng has no voice {voice!r}; list them with espeak-ng --voices")
        lib.espeak_SetParameter(_RATE, rate_wpm, 0)
        state["chunks"].clear()
        state["events"].clear()
        data = text.encode("utf-8") + b"\0"
        buffer = ctypes.create_string_buffer(data, len(data))
        lib.espeak_Synth(buffer, len(data), 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        lib.espeak_Synchronize()
        audio = np.concatenate(state["chunks"]) if state["chunks"] else np.zeros(0, np.int16)
        return audio.astype(np.int16), int(state["rate"]), list(state["events"])


def _in_child(text: str, voice: str, rate_wpm: int) -> tuple[NDArray[np.int16], int, list]:
    """:func:`_synthesize_here` in a forked child (a fresh espeak each time); errors come back as text."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:   # child: synthesize, send the result, leave without running the parent's cleanup
        status = 0
        try:
            os.close(read_end)
            try:
                payload = pickle.dumps(("ok", _synthesize_here(text, voice, rate_wpm)))
            except FaceRegError as exc:
                payload = pickle.dumps(("error", exc.message))
            with os.fdopen(write_end, "wb") as pipe:
                pipe.write(payload)
        except BaseException:
            status = 1
        finally:
            os._exit(status)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        data = pipe.read()
    os.waitpid(pid, 0)
    if not data:
        raise FaceRegError(f"espeak-ng failed on {text[:40]!r}; check it with espeak-ng -w out.wav \"TEXT\"")
    kind, value = pickle.loads(data)
    if kind == "error":
        raise FaceRegError(value)
    return value


def _espeak_phonemes(events: list, sample_count: int, sample_rate: int) -> list[TimedPhoneme]:
    """Phoneme events -> back-to-back intervals; pauses ("_", "_:", "_!", ...) become silence."""
    starts = []
    for name, sample, milliseconds in events:
        # `sample` is exact; audio_position (ms) is the documented field: use it if they disagree
        seconds = sample / sample_rate if abs(sample / sample_rate - milliseconds / 1000) < 0.005 else milliseconds / 1000
        starts.append((SILENCE if name.startswith("_") or not name.strip() else name.strip(), seconds))
    duration = sample_count / sample_rate
    phonemes: list[TimedPhoneme] = []
    if starts[0][1] > 0:
        phonemes.append(TimedPhoneme(SILENCE, 0.0, starts[0][1]))
    for i, (name, start) in enumerate(starts):
        end = starts[i + 1][1] if i + 1 < len(starts) else duration
        if end <= start:
            continue
        if name == SILENCE and phonemes and phonemes[-1].phoneme == SILENCE:
            phonemes[-1] = phonemes[-1]._replace(end_s=end)
        else:
            phonemes.append(TimedPhoneme(name, start, end))
    if phonemes[-1].end_s < duration:
        phonemes.append(TimedPhoneme(SILENCE, phonemes[-1].end_s, duration))
    return phonemes


#: Shortest run of digital silence counted as a closure, and how far before the phoneme event it may end.
CLOSURE_MIN_S = 0.005
CLOSURE_GAP_S = 0.003
#: What a closure leaves of the phoneme before it.
CLOSURE_KEEP_S = 0.010


def closures_to_stops(phonemes: Sequence[TimedPhoneme], audio: ArrayLike, sample_rate: int
                      ) -> list[TimedPhoneme]:
    """Give each phoneme the digital silence just before it (espeak's pre-pause: a stop's closure).

    espeak-ng writes the closure of a stop (its ``prepause``: exact zero samples) *before* the stop's
    phoneme event (synthesize.c, ``Generate``), so in the events the silent closure of "p" in "map" is
    the end of the vowel, and lips would still be open during it. Phoneticians and forced aligners
    count the closure as part of the stop (the lips are shut for a p during its closure). A run of
    zero samples of at least :data:`CLOSURE_MIN_S` ending within :data:`CLOSURE_GAP_S` of a spoken
    phoneme's start, inside a spoken previous phoneme, moves that boundary back to the run's start
    (the previous phoneme keeps :data:`CLOSURE_KEEP_S`). Pauses (``sil``) are left as they are.

    Parameters
    ----------
    phonemes : sequence of TimedPhoneme
        Back to back, as from the phoneme events.
    audio : (k,) array
        The samples they were timed on (int16, or float: zero is ``|x| < 0.5 / 32768``).
    sample_rate : int
        Hz.
    """
    samples = np.asarray(audio)
    silent = samples == 0 if samples.dtype.kind in "iu" else np.abs(samples) < 0.5 / 32768
    out = list(phonemes)
    for i in range(1, len(out)):
        before, phoneme = out[i - 1], out[i]
        if phoneme.phoneme == SILENCE or before.phoneme == SILENCE:
            continue
        lo = int(round((before.start_s + CLOSURE_KEEP_S) * sample_rate))
        hi = min(int(round(phoneme.start_s * sample_rate)), len(silent))
        if hi - lo < CLOSURE_MIN_S * sample_rate:
            continue
        window = silent[lo:hi]
        zeros = np.flatnonzero(window)
        if not len(zeros) or len(window) - (zeros[-1] + 1) > CLOSURE_GAP_S * sample_rate:
            continue                   # no silence right before the phoneme
        sounding = np.flatnonzero(~window[:zeros[-1] + 1])
        run_start = sounding[-1] + 1 if len(sounding) else 0
        if zeros[-1] + 1 - run_start < CLOSURE_MIN_S * sample_rate:
            continue
        boundary = (lo + run_start) / sample_rate
        out[i - 1] = before._replace(end_s=boundary)
        out[i] = phoneme._replace(start_s=boundary)
    return out


#: espeak-ng nasals, and the first letters of its English vowels (SAMPA plus espeak's 0, 3, V, a#, ...).
ESPEAK_NASALS = ("m", "n", "N")
_ESPEAK_VOWEL_START = "aeiouAEIOUV03@{"
#: How far before a vowel's event its release from a nasal is looked for, and the energy windows.
RELEASE_SEARCH_S = 0.04
RELEASE_WINDOW_S = 0.016


def nasal_releases(phonemes: Sequence[TimedPhoneme], audio: ArrayLike, sample_rate: int
                   ) -> list[TimedPhoneme]:
    """Start each vowel that follows a nasal at the nasal's release, not at espeak's late event.

    espeak-ng reports a vowel after a nasal or liquid only once the vowel's start (its formant
    transition) has been generated (synthesize.c: "for vowels following a liquid or nasal, do the
    phoneme event after the vowel-start"), 15 to 30 ms after the vowel sounds. A nasal's release
    is abrupt (the lips or tongue open the mouth and the energy jumps: an acoustic landmark), so
    the boundary moves to the largest jump of log energy from the :data:`RELEASE_WINDOW_S` before a
    time to the one after it (2.5 ms steps) within :data:`RELEASE_SEARCH_S` before the event, when
    that is earlier than the event.
    Liquids and glides (l, r, w, j) open gradually and are left as espeak times them.

    Parameters
    ----------
    phonemes : sequence of TimedPhoneme
        espeak-ng mnemonics, back to back.
    audio : (k,) float array
        The samples they were timed on, in [-1, 1].
    sample_rate : int
        Hz.
    """
    samples = np.asarray(audio, dtype=np.float64).ravel()
    cumulative = np.concatenate([[0.0], np.cumsum(samples ** 2)])
    width = int(round(RELEASE_WINDOW_S * sample_rate))
    out = list(phonemes)
    for i in range(1, len(out)):
        nasal, vowel = out[i - 1], out[i]
        if nasal.phoneme.rstrip("#-") not in ESPEAK_NASALS or vowel.phoneme[0] not in _ESPEAK_VOWEL_START:
            continue
        times = np.arange(max(nasal.start_s + 0.5 * nasal.duration_s, vowel.start_s - RELEASE_SEARCH_S),
                          vowel.start_s + 0.0101, 0.0025)
        if len(times) < 3:
            continue
        at = np.round(times * sample_rate).astype(np.int64)

        def energy(lo, hi):
            lo, hi = np.clip(lo, 0, len(samples)), np.clip(hi, 0, len(samples))
            return (cumulative[hi] - cumulative[lo]) / np.maximum(hi - lo, 1) + 1e-10

        # the jump from the window before a time to the window after it peaks at the release itself
        rise = np.log(energy(at, at + width)) - np.log(energy(at - width, at))
        boundary = float(times[int(np.argmax(rise))])
        if boundary < vowel.start_s:
            out[i - 1] = nasal._replace(end_s=boundary)
            out[i] = vowel._replace(start_s=boundary)
    return out


# --- phoneme files ------------------------------------------------------------------------------------------
_SILENCE_LABELS = {"", "sil", "sp", "spn", "pau", "_", "#", "<eps>", "<sil>", "silence", "<unk>", "noise"}


def _label(text: str) -> str:
    text = text.strip()
    return SILENCE if text.lower() in _SILENCE_LABELS else text


def _decode(path: Path) -> str:
    if not path.is_file():
        raise InputFileError("phoneme file not found", path=path)
    data = path.read_bytes()
    for bom, encoding in ((b"\xff\xfe", "utf-16-le"), (b"\xfe\xff", "utf-16-be"), (b"\xef\xbb\xbf", "utf-8")):
        if data.startswith(bom):
            return data[len(bom):].decode(encoding, errors="replace")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


_TEXTGRID_TOKEN = re.compile(r'"((?:[^"]|"")*)"|\[\s*\d*\s*\]|(?<![\w.])(-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)(?![\w.])|<(exists|absent)>')


def _textgrid_tokens(text: str) -> list:
    """Strings and numbers in file order (Praat reads both text formats this way: keys and the item
    indices in brackets of the long format are skipped)."""
    tokens = []
    for match in _TEXTGRID_TOKEN.finditer(text):
        if match.group(1) is not None:
            tokens.append(match.group(1).replace('""', '"'))
        elif match.group(2) is not None:
            tokens.append(float(match.group(2)))
        elif match.group(3) is not None:
            tokens.append(match.group(3) == "exists")
    return tokens


def read_textgrid(path: Path | str, *, tier: str | None = None) -> list[TimedPhoneme]:
    """The phone tier of a Praat TextGrid (long or short text format) as timed phonemes.

    The tier is `tier` if given, else the interval tier whose name contains "phon" or "segment"
    (Montreal Forced Aligner writes "phones"), else the only interval tier. Empty labels, sil, sp and
    spn are silence.
    """
    path = Path(path)
    tokens = _textgrid_tokens(_decode(path))
    bad = InputFileError("not a Praat TextGrid (expected File type = \"ooTextFile\", Object class = "
                         "\"TextGrid\"); save it from Praat as a text file", path=path)
    if len(tokens) < 6 or tokens[0] != "ooTextFile" or tokens[1] != "TextGrid":
        raise bad
    position = 2
    tiers: list[tuple[str, list[TimedPhoneme]]] = []
    try:
        position += 2                               # xmin, xmax
        if not isinstance(tokens[position], bool) or not tokens[position]:
            raise bad
        count = int(tokens[position + 1])
        position += 2
        for _ in range(count):
            kind, name = tokens[position], tokens[position + 1]
            size = int(tokens[position + 4])
            position += 5
            width = 3 if kind == "IntervalTier" else 2
            rows = tokens[position: position + width * size]
            if len(rows) != width * size:
                raise IndexError
            position += width * size
            if kind == "IntervalTier":
                tiers.append((str(name), [TimedPhoneme(_label(str(rows[i + 2])), float(rows[i]), float(rows[i + 1]))
                                          for i in range(0, len(rows), 3)]))
    except (IndexError, TypeError, ValueError):
        raise InputFileError("TextGrid is truncated or malformed (a tier has fewer intervals than it "
                             "declares); save it again from Praat", path=path) from None
    if tier is not None:
        chosen = [t for t in tiers if t[0] == tier]
        if not chosen:
            raise InputFileError(f"no interval tier named {tier!r}; it has {[t[0] for t in tiers]}", path=path)
    else:
        chosen = [t for t in tiers if "phon" in t[0].lower() or "segment" in t[0].lower()] or \
            (tiers if len(tiers) == 1 else [])
        if not chosen:
            raise InputFileError(f"cannot tell the phone tier among {[t[0] for t in tiers]}; name it "
                                 "\"phones\"", path=path)
    return check_timeline(chosen[0][1], path=path)


_START = ("start", "begin", "tmin", "onset", "start_s", "begin_s", "start_time", "starttime", "from")
_END = ("end", "stop", "tmax", "offset", "end_s", "end_time", "endtime", "to")
_DURATION = ("duration", "dur", "length", "duration_s")
_PHONE = ("phone", "phoneme", "phones", "label", "text", "segment", "symbol", "mark")


def read_phoneme_table(path: Path | str) -> list[TimedPhoneme]:
    """Timed phonemes from a CSV/TSV table with a header.

    Columns by name (case-insensitive): start (Begin, tmin, onset), end (End, tmax, offset) or
    duration, and the phone (Label, phone, phoneme, text). A Type column (Montreal Forced Aligner's
    CSV: ``Begin,End,Label,Type,Speaker``) keeps the "phones" rows. Without a header: start, end, phone.
    """
    path = Path(path)
    text = _decode(path)
    lines = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise InputFileError("the phoneme table is empty", path=path)
    delimiter = "\t" if "\t" in lines[0] else (";" if lines[0].count(";") > lines[0].count(",") else ",")
    rows = [[cell.strip() for cell in row] for row in csv.reader(lines, delimiter=delimiter)]
    header = [cell.lower() for cell in rows[0]]

    def column(names: Sequence[str]) -> int | None:
        return next((header.index(n) for n in names if n in header), None)

    def number(cell: str) -> bool:
        try:
            float(cell)
            return True
        except ValueError:
            return False

    start, end, duration, phone, kind = column(_START), column(_END), column(_DURATION), column(_PHONE), column(("type", "tier"))
    if len(rows[0]) >= 3 and number(rows[0][0]) and number(rows[0][1]):     # no header: start, end, phone
        start, end, phone, duration, kind, body = 0, 1, 2, None, None, rows
    else:
        body = rows[1:]
        if start is None or phone is None or (end is None and duration is None):
            raise InputFileError(f"the header {rows[0]} needs start (or begin), end (or duration) and phone "
                                 "(or label) columns", path=path)
    if kind is not None and any(r[kind].lower() in ("phones", "phone") for r in body if len(r) > kind):
        body = [r for r in body if len(r) > kind and r[kind].lower() in ("phones", "phone")]
    phonemes = []
    for number, row in enumerate(body, start=2 if body is not rows else 1):
        try:
            t0 = float(row[start])
            t1 = float(row[end]) if end is not None else t0 + float(row[duration])
            phonemes.append(TimedPhoneme(_label(row[phone]), t0, t1))
        except (IndexError, ValueError):
            raise InputFileError(f"row {number} ({delimiter.join(row)!r}) has no number of seconds in its "
                                 "start/end columns or misses the phone", path=path) from None
    return check_timeline(phonemes, path=path)


def check_timeline(phonemes: list[TimedPhoneme], *, path: Path | None = None) -> list[TimedPhoneme]:
    """Sorted, non-overlapping intervals with silence filling the gaps (and from 0 s to the first)."""
    if not phonemes:
        raise InputFileError("no phonemes in the file", path=path)
    phonemes = sorted(phonemes, key=lambda p: p.start_s)
    out: list[TimedPhoneme] = []
    cursor = 0.0
    for p in phonemes:
        if not (np.isfinite(p.start_s) and np.isfinite(p.end_s)) or p.start_s < 0 or p.end_s <= p.start_s:
            raise InputFileError(f"phoneme {p.phoneme!r} has times {p.start_s}..{p.end_s} s: times must be "
                                 ">= 0 and end after start", path=path)
        if p.start_s < cursor - 1e-6:
            raise InputFileError(f"phoneme {p.phoneme!r} at {p.start_s:g} s overlaps the one before it "
                                 f"(ending at {cursor:g} s)", path=path)
        if p.start_s > cursor + 1e-6:
            out.append(TimedPhoneme(SILENCE, cursor, p.start_s))
        out.append(TimedPhoneme(p.phoneme, max(p.start_s, cursor), p.end_s))
        cursor = p.end_s
    merged: list[TimedPhoneme] = []
    for p in out:      # one silence for consecutive pauses
        if merged and p.phoneme == SILENCE and merged[-1].phoneme == SILENCE:
            merged[-1] = merged[-1]._replace(end_s=p.end_s)
        else:
            merged.append(p)
    return merged


def read_phonemes(path: Path | str) -> list[TimedPhoneme]:
    """Timed phonemes from a .TextGrid or a .csv/.tsv/.txt table (by content: a TextGrid starts with
    ``File type = "ooTextFile"``)."""
    path = Path(path)
    text = _decode(path)
    if "ooTextFile" in text[:200]:
        return read_textgrid(path)
    if path.suffix.lower() == ".textgrid":
        raise InputFileError("not a Praat TextGrid (no File type = \"ooTextFile\" header)", path=path)
    return read_phoneme_table(path)
