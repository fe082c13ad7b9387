"""MPEG-4 facial animation (ISO/IEC 14496-2 FBA): tables, FAPU, expression and viseme recipes.

Reference: ``../shared/docs/mpeg4-facial-animation.md``. Frame: +x the face's left, +y up, +z forward.

* :mod:`facereg.mpeg4.tables` - the 68 FAPs, 84 feature points, iBUG-68 correspondences, FAPU
  definitions, AU library, expressions, visemes, phoneme maps (plain Python data);
* :mod:`facereg.mpeg4.fapu` - :func:`measure_fapu` on a neutral face, :class:`Fapu`;
* :mod:`facereg.mpeg4.recipes` - expressions and visemes as FAP vectors, FAP 1/2 blending,
  phoneme strings to viseme tracks and FAP streams.
* :mod:`facereg.mpeg4.speech` - timed phonemes (espeak-ng, ARPAbet, IPA, SAMPA) to visemes with
  coarticulation (dominance blend), FAP values or ARKit mouth-shape weights, lip-sync measures.

.fap files are read and written by :mod:`facereg.io.fap`.
"""

from facereg.mpeg4.fapu import Fapu, feature_points_from_ibug68, measure_fapu
from facereg.mpeg4.recipes import (VisemeEvent, blend_expressions, blend_visemes, combine_action_units,
                                   expand_high_level, expression_faps, mirror_faps, phonemes_to_fap_stream,
                                   phonemes_to_visemes, viseme_faps, visemes_to_stream)
from facereg.mpeg4.tables import (EXPRESSIONS, FAPS, FAP_BY_NAME, FEATURE_POINTS, IBUG68_TO_FP,
                                  SURFACE_FEATURE_POINTS, VISEMES, Fap, FeaturePoint)

__all__ = [
    "EXPRESSIONS", "FAPS", "FAP_BY_NAME", "FEATURE_POINTS", "IBUG68_TO_FP", "SURFACE_FEATURE_POINTS",
    "VISEMES", "Fap", "FeaturePoint", "Fapu", "VisemeEvent", "blend_expressions", "blend_visemes",
    "combine_action_units", "expand_high_level", "expression_faps", "feature_points_from_ibug68",
    "measure_fapu", "mirror_faps", "phonemes_to_fap_stream", "phonemes_to_visemes", "viseme_faps",
    "visemes_to_stream",
]
