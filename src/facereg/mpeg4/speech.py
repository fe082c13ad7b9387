"""Speech: timed phonemes -> visemes with coarticulation -> MPEG-4 FAPs or ARKit mouth shapes.

* :func:`phoneme_visemes` - MPEG-4 viseme ids (0..14) of phonemes in espeak-ng's mnemonics, ARPAbet
  (CMUdict, Montreal Forced Aligner's english_us_arpa), IPA (MFA's english_mfa) or SAMPA;
* :func:`viseme_weights` - coarticulation as a dominance blend (Cohen & Massaro 1993): each phoneme
  has a dominance over time, flat in its middle and falling off as a Gaussian (time constant by
  class: bilabials and labiodentals short and strong, so the lips close; alveolars and velars weak,
  so they take the shape of their vowels); every viseme's weight is its phonemes' share of the total
  dominance. The weights sum to 1 at every instant and change smoothly: overlapping ramps, no steps;
* :func:`step_viseme_weights` - the FAP 1 cross-fade of :func:`facereg.mpeg4.recipes.visemes_to_stream`
  (each viseme ramps in over 60 ms at its phoneme's start, no look-ahead): the peer the bench compares;
* :func:`viseme_fap_values` / :func:`speech_animation` - weights x the viseme FAP recipes
  (:data:`~facereg.mpeg4.tables.VISEMES`) played on an :class:`~facereg.mpeg4.face.Mpeg4Face`;
* :data:`ARKIT_VISEMES` / :func:`arkit_weights` - each viseme as ARKit blendshape weights (our
  recipes), for rigs with ARKit's names (``jawOpen``, ``mouthFunnel``, ``mouthSmile_L`` or
  ``mouthSmileLeft``, ...);
* :func:`audio_envelope`, :func:`lipsync_correlation`, :func:`viseme_timing_errors` - the lip-sync
  check: mouth opening against the audio's RMS envelope, and viseme times against phoneme times.
"""

from __future__ import annotations

import re
import unicodedata
from typing import Mapping, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.errors import FaceRegError
from facereg.io.speech import SILENCE, TimedPhoneme
from facereg.mpeg4.tables import ARPABET_TO_VISEME, SAMPA_TO_VISEME, VISEMES

VISEME_COUNT = 15

# --- phonemes -> visemes ---------------------------------------------------------------------------------
#: espeak-ng English mnemonics that are not SAMPA, -> SAMPA (espeak-ng's phsource/ph_english).
ESPEAK_TO_SAMPA: Mapping[str, str] = {
    "a#": "@", "aa": "A:", "A@": "A:", "A:": "A:", "e@": "E", "i@": "I", "i@3": "I", "U@": "U", "o@": "O:",
    "O@": "O:", "aI@": "aI", "aI3": "aI", "aU@": "aU", "@L": "l", "@2": "@", "@5": "@", "3": "3:", "0": "Q",
    "0@": "O:", "I2": "I", "I#": "I", "E2": "E", "E3": "E", "oU": "@U", "oU#": "@U", "r-": "r", "t#": "t",
    "d#": "d", "z#": "z", "l/": "l", "n-": "n", "?": "k", "C": "x", "IR": "I", "VR": "V", "a2": "a", "@-": "@",
    "j": "j", "w": "w", "h": "h",
}

#: IPA (Montreal Forced Aligner's english_mfa phone set and common English IPA) -> SAMPA.
IPA_TO_SAMPA: Mapping[str, str] = {
    "p": "p", "b": "b", "m": "m", "f": "f", "v": "v", "θ": "T", "ð": "D", "t": "t", "d": "d", "k": "k",
    "ɡ": "g", "g": "g", "ŋ": "N", "h": "h", "x": "x", "s": "s", "z": "z", "ʃ": "S", "ʒ": "Z", "tʃ": "tS",
    "t͡ʃ": "tS", "dʒ": "dZ", "d͡ʒ": "dZ", "n": "n", "l": "l", "ɫ": "l", "r": "r", "ɹ": "r", "ɾ": "t",
    "j": "j", "w": "w", "ʍ": "w", "ʔ": "k", "c": "k", "ɟ": "g", "ç": "x", "ɲ": "n", "ʎ": "l",
    "ɑ": "A", "ɑː": "A:", "a": "a", "aː": "A:", "æ": "{", "ɐ": "V", "ʌ": "V", "ə": "@", "ɚ": "3:", "ɝ": "3:",
    "ɜ": "3:", "ɜː": "3:", "ɛ": "E", "ɛː": "E", "e": "e", "eː": "e", "eɪ": "eI", "ej": "eI", "ɪ": "I",
    "i": "i", "iː": "i:", "ɔ": "O", "ɔː": "O:", "ɒ": "Q", "ɒː": "Q", "o": "o", "oː": "o", "oʊ": "@U",
    "ow": "@U", "əʊ": "@U", "ʊ": "U", "u": "u", "uː": "u:", "ʉ": "u", "ʉː": "u:", "aɪ": "aI", "aj": "aI",
    "aʊ": "aU", "aw": "aU", "ɔɪ": "OI", "ɔj": "OI", "ɪə": "I", "eə": "E", "ʊə": "U", "y": "u", "ø": "o",
}

_IPA_MARKS = "ˈˌʰʲʷˠˤ̩̪̯̃ˑ"


def _ipa_key(symbol: str) -> str:
    stripped = "".join(c for c in unicodedata.normalize("NFD", symbol)
                       if c not in _IPA_MARKS and not (unicodedata.combining(c) and c != "\u0361"))
    return unicodedata.normalize("NFC", stripped)


def _sampa_viseme(symbol: str) -> int | None:
    if symbol in SAMPA_TO_VISEME:
        return SAMPA_TO_VISEME[symbol]
    if symbol in ESPEAK_TO_SAMPA:
        return SAMPA_TO_VISEME.get(ESPEAK_TO_SAMPA[symbol])
    trimmed = re.sub(r"[#/\-;!'\",%=0-9]+$", "", symbol)
    trimmed = trimmed.lstrip("'\",%=")
    if trimmed and trimmed != symbol:
        return _sampa_viseme(trimmed)
    return None


def _ipa_viseme(symbol: str) -> int | None:
    key = _ipa_key(symbol)
    for candidate in (key, key.replace("ː", "")):
        if candidate in IPA_TO_SAMPA:
            return SAMPA_TO_VISEME[IPA_TO_SAMPA[candidate]]
    if len(key) > 1 and key[0] in IPA_TO_SAMPA:     # unlisted diphthong or cluster: its first sound
        return SAMPA_TO_VISEME[IPA_TO_SAMPA[key[0]]]
    return None


def _arpabet_viseme(symbol: str) -> int | None:
    return ARPABET_TO_VISEME.get(symbol.upper().rstrip("012"))


def _guess_alphabet(symbols: Sequence[str]) -> str:
    spoken = [s for s in symbols if s != SILENCE]
    # all upper case and mostly ARPAbet: ARPAbet (so a typo is reported as a bad ARPAbet symbol)
    if spoken and all(s == s.upper() for s in spoken) and \
            2 * sum(_arpabet_viseme(s) is not None for s in spoken) >= len(spoken):
        return "arpabet"
    if any(not s.isascii() for s in spoken):
        return "ipa"
    return "sampa"


def phoneme_visemes(phonemes: Sequence[TimedPhoneme] | Sequence[str], *, alphabet: str = "auto",
                    source: str = "phonemes") -> NDArray[np.int64]:
    """(P,) MPEG-4 viseme ids (0 = silence) of a phoneme sequence.

    Parameters
    ----------
    phonemes : sequence of TimedPhoneme or str
    alphabet : {"auto", "espeak", "arpabet", "ipa", "sampa"}
        "auto" reads ARPAbet when every symbol is an upper-case ARPAbet one (stress digits allowed),
        IPA when a symbol is not ASCII, else SAMPA with espeak-ng's extensions. IPA falls back to
        SAMPA per symbol (aligners mix ASCII letters in).
    source : str
        Named in the error message (the phoneme file).
    """
    if alphabet not in ("auto", "espeak", "arpabet", "ipa", "sampa"):
        raise ValueError(f"alphabet must be auto, espeak, arpabet, ipa or sampa, got {alphabet!r}")
    symbols = [p.phoneme if isinstance(p, TimedPhoneme) else str(p) for p in phonemes]
    if alphabet == "auto":
        alphabet = _guess_alphabet(symbols)
    readers = {"arpabet": (_arpabet_viseme,), "ipa": (_ipa_viseme, _sampa_viseme),
               "sampa": (_sampa_viseme,), "espeak": (_sampa_viseme,)}[alphabet]
    visemes = np.zeros(len(symbols), dtype=np.int64)
    for i, symbol in enumerate(symbols):
        if symbol == SILENCE:
            continue
        viseme = next((v for v in (read(symbol) for read in readers) if v is not None), None)
        if viseme is None:
            where = f" at {phonemes[i].start_s:.3f} s" if isinstance(phonemes[i], TimedPhoneme) else ""
            raise FaceRegError(f"{source}: unknown {alphabet} phoneme {symbol!r}{where}; use ARPAbet (AA1, P, "
                               "CH), IPA, SAMPA or espeak-ng symbols, and sil/sp or an empty label for silence")
        visemes[i] = viseme
    return visemes


# --- coarticulation -------------------------------------------------------------------------------------
class Dominance(NamedTuple):
    strength: float       # alpha: peak dominance
    ramp_s: float         # Gaussian time constant of the fall-off outside the segment's middle


#: Dominance per viseme class and articulatory group (our values, in the spirit of Cohen & Massaro's,
#: whose dominances are per parameter). "opening" (jaw and lip aperture): lip closures and lip-teeth
#: contacts strongest, the tongue consonants fairly strong too (the jaw rises for t, s, n); "shape"
#: (lip width, rounding, protrusion): the tongue consonants weak, so the lips anticipate and keep
#: the vowels' rounding or spreading.
DOMINANCE: Mapping[str, Mapping[int, Dominance]] = {
    "opening": {
        0: Dominance(1.0, 0.060),                                     # silence: the mouth rests
        1: Dominance(4.0, 0.035), 2: Dominance(3.0, 0.035),           # p b m; f v
        3: Dominance(1.0, 0.040), 4: Dominance(1.2, 0.040), 5: Dominance(0.8, 0.040),    # th; t d; k g
        6: Dominance(1.5, 0.045), 7: Dominance(1.5, 0.040), 8: Dominance(1.0, 0.040),    # ch sh; s z; n l
        9: Dominance(0.9, 0.050),                                     # r
        10: Dominance(1.0, 0.060), 11: Dominance(1.0, 0.055), 12: Dominance(1.0, 0.055),  # vowels
        13: Dominance(1.0, 0.060), 14: Dominance(1.0, 0.060),
    },
    "shape": {
        0: Dominance(1.0, 0.060),
        1: Dominance(4.0, 0.035), 2: Dominance(3.0, 0.035),
        3: Dominance(0.6, 0.040), 4: Dominance(0.35, 0.040), 5: Dominance(0.3, 0.040),
        6: Dominance(1.5, 0.045), 7: Dominance(0.8, 0.040), 8: Dominance(0.35, 0.040),
        9: Dominance(0.9, 0.050),
        10: Dominance(1.0, 0.060), 11: Dominance(1.0, 0.055), 12: Dominance(1.0, 0.055),
        13: Dominance(1.2, 0.060), 14: Dominance(1.4, 0.060),         # rounded vowels spread furthest
    },
}
GROUPS = tuple(DOMINANCE)

#: Anticipation: dominance reaches further ahead of a segment than behind it (lips lead the sound).
ANTICIPATION = 1.3


def _segments(phonemes: Sequence[TimedPhoneme]) -> tuple[NDArray, NDArray]:
    starts = np.array([p.start_s for p in phonemes], dtype=np.float64)
    ends = np.array([p.end_s for p in phonemes], dtype=np.float64)
    return starts, ends


def phoneme_dominance(phonemes: Sequence[TimedPhoneme], visemes: ArrayLike, times: ArrayLike, *,
                      group: str = "opening") -> NDArray[np.float64]:
    """(T, P) log-dominance of each phoneme at each time.

    Flat (log alpha) over the segment's middle, the segment minus one ramp time constant at each
    end, then Gaussian: ``log alpha - (distance / tau)^2``, tau = the class's ramp, times
    :data:`ANTICIPATION` before the segment. Continuous with a continuous first derivative.
    """
    visemes = np.asarray(visemes, dtype=np.int64)
    times = np.asarray(times, dtype=np.float64)
    starts, ends = _segments(phonemes)
    table = DOMINANCE[group]
    strength = np.array([table[v].strength for v in visemes])
    ramp = np.array([table[v].ramp_s for v in visemes])
    half = (ends - starts) / 2
    core = np.maximum(half - ramp, 0.0)           # half-width of the flat middle
    centre = (starts + ends) / 2
    offset = times[:, None] - centre[None]
    before = np.maximum(-offset - core[None], 0.0) / (ramp * ANTICIPATION)[None]
    after = np.maximum(offset - core[None], 0.0) / ramp[None]
    return np.log(strength)[None] - before ** 2 - after ** 2


def viseme_weights(phonemes: Sequence[TimedPhoneme], times: ArrayLike, *, visemes: ArrayLike | None = None,
                   alphabet: str = "auto", group: str = "opening") -> NDArray[np.float64]:
    """(T, 15) viseme weights at `times` (s) with coarticulation; rows sum to 1 (column 0 = rest).

    Each phoneme's share of the summed dominances (:func:`phoneme_dominance`), added up per viseme
    (a softmax over the log-dominances, so far from every phoneme the nearest one still wins), for
    one articulatory `group` ("opening" or "shape", see :data:`DOMINANCE`).
    """
    visemes = phoneme_visemes(phonemes, alphabet=alphabet) if visemes is None else np.asarray(visemes, np.int64)
    log_dominance = phoneme_dominance(phonemes, visemes, times, group=group)
    log_dominance -= log_dominance.max(axis=1, keepdims=True)
    share = np.exp(log_dominance)
    share /= share.sum(axis=1, keepdims=True)
    one_hot = np.zeros((len(visemes), VISEME_COUNT))
    one_hot[np.arange(len(visemes)), visemes] = 1.0
    return share @ one_hot


def step_viseme_weights(phonemes: Sequence[TimedPhoneme], times: ArrayLike, *, visemes: ArrayLike | None = None,
                        transition_s: float = 0.06, alphabet: str = "auto", group: str = "opening"
                        ) -> NDArray[np.float64]:
    """(T, 15) weights of the FAP 1 cross-fade (:func:`facereg.mpeg4.recipes.visemes_to_stream`): at a
    phoneme's start its viseme ramps in linearly over `transition_s` from the previous one (the same
    for every `group`)."""
    visemes = phoneme_visemes(phonemes, alphabet=alphabet) if visemes is None else np.asarray(visemes, np.int64)
    times = np.asarray(times, dtype=np.float64)
    starts, _ = _segments(phonemes)
    index = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(visemes) - 1)
    previous = np.where(index > 0, visemes[np.maximum(index - 1, 0)], 0)
    ramp = np.clip((times - starts[index]) / transition_s, 0.0, 1.0) if transition_s > 0 else np.ones(len(times))
    weights = np.zeros((len(times), VISEME_COUNT))
    rows = np.arange(len(times))
    np.add.at(weights, (rows, visemes[index]), ramp)
    np.add.at(weights, (rows, previous), 1.0 - ramp)
    return weights


def frame_times(duration_s: float, frame_rate: float) -> NDArray[np.float64]:
    """(f,) frame times k / frame_rate covering [0, duration_s] (the last frame at or after the end)."""
    if not np.isfinite(frame_rate) or frame_rate <= 0:
        raise FaceRegError(f"--fps: frame rate must be > 0, got {frame_rate}")
    frames = int(np.ceil(duration_s * frame_rate - 1e-9)) + 1
    return np.arange(frames) / frame_rate


# --- MPEG-4 ---------------------------------------------------------------------------------------------------
#: Scale of the viseme FAP recipes in connected speech: they are full articulations (an A: opens the jaw
#: as far as a jaw drop, ~38 mm between the lips of the ICT face); speech opens about half as far.
SPEECH_INTENSITY = 0.5

_VISEME_FAPS = np.array([[VISEMES[v].faps.get(n, 0.0) for n in range(1, 69)] for v in range(VISEME_COUNT)])
#: FAPs of the "shape" group (lip width, corners, protrusion); every other viseme FAP is "opening".
SHAPE_FAPS = (6, 7, 12, 13, 16, 17, 53, 54, 59, 60)
_SHAPE_COLUMNS = np.isin(np.arange(1, 69), SHAPE_FAPS)


def viseme_fap_values(weights: ArrayLike | Mapping[str, ArrayLike], *, intensity: float = SPEECH_INTENSITY
                      ) -> NDArray[np.float64]:
    """(T, 68) low-level FAP values (FAPU) of (T, 15) viseme weights: the weighted viseme recipes,
    times `intensity`. Given ``{"opening": W1, "shape": W2}``, the shape FAPs (:data:`SHAPE_FAPS`)
    follow W2 and the others W1."""
    if isinstance(weights, Mapping):
        opening = np.asarray(weights["opening"], dtype=np.float64) @ _VISEME_FAPS
        shape = np.asarray(weights["shape"], dtype=np.float64) @ _VISEME_FAPS
        return intensity * np.where(_SHAPE_COLUMNS[None], shape, opening)
    return intensity * (np.asarray(weights, dtype=np.float64) @ _VISEME_FAPS)


def group_weights(phonemes: Sequence[TimedPhoneme], times: ArrayLike, *, visemes: ArrayLike | None = None,
                  alphabet: str = "auto", coarticulation: bool = True) -> dict[str, NDArray[np.float64]]:
    """``{"opening": (T, 15), "shape": (T, 15)}`` viseme weights (:func:`viseme_weights`, or the step
    cross-fade :func:`step_viseme_weights` without `coarticulation`)."""
    visemes = phoneme_visemes(phonemes, alphabet=alphabet) if visemes is None else np.asarray(visemes, np.int64)
    blend = viseme_weights if coarticulation else step_viseme_weights
    return {group: blend(phonemes, times, visemes=visemes, group=group) for group in GROUPS}


def speech_animation(face, phonemes: Sequence[TimedPhoneme], *, duration_s: float | None = None,
                     frame_rate: float = 25.0, alphabet: str = "auto", coarticulation: bool = True,
                     intensity: float = 1.0, name: str = "speech"):
    """An :class:`~facereg.mpeg4.animate.Mpeg4Animation` of `face` (an Mpeg4Face) speaking `phonemes`.

    Frames at k / frame_rate over [0, duration_s] (default: the end of the last phoneme); the viseme
    weights per frame are in the animation's FAP values, see :func:`viseme_weights`; `intensity`
    scales :data:`SPEECH_INTENSITY`.
    """
    from facereg.mpeg4.animate import animation
    from facereg.mpeg4.deform import effective_faps

    duration = phonemes[-1].end_s if duration_s is None else duration_s
    times = frame_times(duration, frame_rate)
    weights = group_weights(phonemes, times, alphabet=alphabet, coarticulation=coarticulation)
    values = effective_faps(viseme_fap_values(weights, intensity=SPEECH_INTENSITY * intensity))
    return animation(face, values, frame_rate=frame_rate, name=name)


# --- ARKit ------------------------------------------------------------------------------------------------------
#: Each viseme as ARKit blendshape weights (our recipes; shapes a rig lacks are left out).
ARKIT_VISEMES: Mapping[int, Mapping[str, float]] = {
    0: {},
    1: {"mouthClose": 0.1, "jawOpen": 0.1, "mouthPress_L": 0.5, "mouthPress_R": 0.5, "mouthRollLower": 0.25,
        "mouthRollUpper": 0.2},
    2: {"mouthRollLower": 0.55, "mouthUpperUp_L": 0.2, "mouthUpperUp_R": 0.2, "jawOpen": 0.08},
    3: {"jawOpen": 0.18, "mouthLowerDown_L": 0.15, "mouthLowerDown_R": 0.15, "tongueOut": 0.3},
    4: {"jawOpen": 0.15, "mouthStretch_L": 0.1, "mouthStretch_R": 0.1},
    5: {"jawOpen": 0.25, "mouthStretch_L": 0.1, "mouthStretch_R": 0.1},
    6: {"mouthFunnel": 0.5, "mouthShrugUpper": 0.25, "jawOpen": 0.12, "mouthUpperUp_L": 0.15,
        "mouthUpperUp_R": 0.15},
    7: {"jawOpen": 0.07, "mouthStretch_L": 0.3, "mouthStretch_R": 0.3, "mouthSmile_L": 0.1, "mouthSmile_R": 0.1},
    8: {"jawOpen": 0.18, "mouthLowerDown_L": 0.1, "mouthLowerDown_R": 0.1},
    9: {"mouthPucker": 0.35, "mouthFunnel": 0.25, "jawOpen": 0.12},
    10: {"jawOpen": 0.65, "mouthLowerDown_L": 0.25, "mouthLowerDown_R": 0.25},
    11: {"jawOpen": 0.4, "mouthStretch_L": 0.3, "mouthStretch_R": 0.3, "mouthLowerDown_L": 0.15,
         "mouthLowerDown_R": 0.15},
    12: {"jawOpen": 0.18, "mouthSmile_L": 0.35, "mouthSmile_R": 0.35, "mouthStretch_L": 0.2, "mouthStretch_R": 0.2},
    13: {"jawOpen": 0.45, "mouthFunnel": 0.55, "mouthPucker": 0.2},
    14: {"jawOpen": 0.15, "mouthPucker": 0.75, "mouthFunnel": 0.3},
}

ARKIT_MOUTH_SHAPES = tuple(sorted({name for recipe in ARKIT_VISEMES.values() for name in recipe}))


def arkit_key(name: str) -> str:
    """Comparable form of an ARKit name: ``mouthSmile_L``, ``mouthSmileLeft`` and ``MouthSmileLeft`` ->
    ``mouthsmile_l`` (Live Link Face and Apple spell Left/Right out; ICT and many rigs write _L/_R)."""
    key = name.strip()
    key = re.sub(r"(?i)(?:_|)(left)$", "_L", key)
    key = re.sub(r"(?i)(?:_|)(right)$", "_R", key)
    key = re.sub(r"(?i)\.(l|r)$", r"_\1", key)           # Blender's .L/.R
    return key.lower()


def arkit_columns(target_names: Sequence[str]) -> dict[str, int]:
    """Recipe shape name -> column in `target_names`, for the mouth shapes the rig has."""
    index = {arkit_key(name): i for i, name in enumerate(target_names)}
    return {shape: index[arkit_key(shape)] for shape in ARKIT_MOUTH_SHAPES if arkit_key(shape) in index}


#: ARKit shapes of the "shape" group (lip width, rounding, protrusion); the others are "opening".
#: mouthFunnel is not among them: it rounds the lips *open* (13 mm between the lip midpoints on the
#: ICT shapes every facereg rig carries, a third of jawOpen), so it is lip aperture, which must follow
#: the consonants' closures; the rounding that spreads over neighbouring consonants is mouthPucker's.
ARKIT_SHAPE_GROUP = ("mouthPucker", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L",
                     "mouthStretch_R", "mouthShrugUpper", "mouthShrugLower")


def arkit_weights(weights: ArrayLike | Mapping[str, ArrayLike], target_names: Sequence[str], *,
                  intensity: float = 1.0, source: str = "rig") -> NDArray[np.float64]:
    """(T, K) morph weights in [0, 1] of a rig with `target_names` for (T, 15) viseme weights times
    `intensity` (shapes no recipe uses stay 0). Given ``{"opening": W1, "shape": W2}``, the shapes
    of :data:`ARKIT_SHAPE_GROUP` follow W2 and the others W1."""
    columns = arkit_columns(target_names)
    if "jawOpen" not in columns:
        raise FaceRegError(f"{source}: no ARKit jawOpen morph target among {len(target_names)} targets; "
                           "give a rig with ARKit's names (facereg rig) or a registered OBJ")
    recipe = np.zeros((VISEME_COUNT, len(target_names)))
    for viseme, shapes in ARKIT_VISEMES.items():
        for shape, value in shapes.items():
            if shape in columns:
                recipe[viseme, columns[shape]] = value
    if isinstance(weights, Mapping):
        shape_columns = np.zeros(len(target_names), dtype=bool)
        shape_columns[[columns[n] for n in ARKIT_SHAPE_GROUP if n in columns]] = True
        mixed = np.where(shape_columns[None], np.asarray(weights["shape"], dtype=np.float64) @ recipe,
                         np.asarray(weights["opening"], dtype=np.float64) @ recipe)
    else:
        mixed = np.asarray(weights, dtype=np.float64) @ recipe
    return np.clip(intensity * mixed, 0.0, 1.0)


# --- lip-sync check ---------------------------------------------------------------------------------------------
def audio_envelope(audio: ArrayLike, sample_rate: int, times: ArrayLike, *, window_s: float = 0.04
                   ) -> NDArray[np.float64]:
    """(T,) RMS of the audio in a `window_s` window centred on each time (0 outside the audio)."""
    samples = np.asarray(audio, dtype=np.float64).ravel()
    cumulative = np.concatenate([[0.0], np.cumsum(samples ** 2)])
    centre = np.asarray(times, dtype=np.float64) * sample_rate
    half = window_s * sample_rate / 2
    lo = np.clip(np.round(centre - half).astype(np.int64), 0, len(samples))
    hi = np.clip(np.round(centre + half).astype(np.int64), 0, len(samples))
    count = np.maximum(hi - lo, 1)
    return np.sqrt(np.maximum(cumulative[hi] - cumulative[lo], 0.0) / count)


def lipsync_correlation(opening: ArrayLike, envelope: ArrayLike, *, frame_rate: float,
                        max_lag_s: float = 0.2) -> tuple[float, float, float]:
    """Pearson correlation of mouth opening and audio envelope at lag 0, the best correlation within
    +-`max_lag_s`, and that lag (s; > 0: the mouth moves after the sound)."""
    a = np.asarray(opening, dtype=np.float64)
    b = np.asarray(envelope, dtype=np.float64)

    def pearson(x, y):
        if len(x) < 3 or x.std() == 0 or y.std() == 0:
            return 0.0
        return float(np.corrcoef(x, y)[0, 1])

    at_zero = pearson(a, b)
    best, best_lag = at_zero, 0.0
    for lag in range(-int(max_lag_s * frame_rate), int(max_lag_s * frame_rate) + 1):
        x, y = (a[lag:], b[:len(b) - lag]) if lag >= 0 else (a[:lag], b[-lag:])
        value = pearson(x, y)
        if value > best:
            best, best_lag = value, lag / frame_rate
    return at_zero, best, best_lag


class TimingErrors(NamedTuple):
    centre_ms: NDArray[np.float64]    # (k,) viseme centre - phoneme centre, per checked phoneme
    onset_ms: NDArray[np.float64]     # (k,) time the viseme's weight first reaches half its peak - phoneme start
    phonemes: list[str]


def viseme_timing_errors(phonemes: Sequence[TimedPhoneme], weights: ArrayLike, times: ArrayLike, *,
                         visemes: ArrayLike | None = None, alphabet: str = "auto") -> TimingErrors:
    """Viseme timing against phoneme timing, per spoken phoneme whose viseme differs from both
    neighbours' (the only ones whose own viseme can be seen).

    In a window of the phoneme +- its neighbours, the viseme's weight curve (T, 15) at `times`: its
    centre is the middle of the run around the peak where it stays >= half the peak; its onset is
    where that run starts.
    """
    visemes = phoneme_visemes(phonemes, alphabet=alphabet) if visemes is None else np.asarray(visemes, np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    centres, onsets, names = [], [], []
    for i in range(1, len(phonemes) - 1):
        v = visemes[i]
        if v == 0 or v == visemes[i - 1] or v == visemes[i + 1]:
            continue
        window = np.flatnonzero((times >= phonemes[i - 1].start_s) & (times <= phonemes[i + 1].end_s))
        if len(window) < 3:
            continue
        curve = weights[window, v]
        peak = int(np.argmax(curve))
        if curve[peak] <= 0:
            continue
        above = curve >= curve[peak] / 2
        lo = peak
        while lo > 0 and above[lo - 1]:
            lo -= 1
        hi = peak
        while hi < len(curve) - 1 and above[hi + 1]:
            hi += 1
        t = times[window]
        centres.append(((t[lo] + t[hi]) / 2 - (phonemes[i].start_s + phonemes[i].end_s) / 2) * 1000)
        onsets.append((t[lo] - phonemes[i].start_s) * 1000)
        names.append(phonemes[i].phoneme)
    return TimingErrors(np.array(centres), np.array(onsets), names)
