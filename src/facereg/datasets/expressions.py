"""The six Ekman expressions as ICT-FaceKit shape weights, from the EMFACS prototypes.

Each expression is a set of FACS action units (Friesen & Ekman's EMFACS prototypes) with an
intensity per AU; each AU becomes the ICT shapes the ICT README pairs with it
(:data:`facereg.models.ict.FACS_TO_SHAPES`), each at the AU's intensity (ARKit-style weights,
1 = the full shape). Recipe (AU: intensity):

==========  ==============================  ===================================================
expression  EMFACS AUs                      AU intensities -> ICT shapes
==========  ==============================  ===================================================
neutral     (none)                          all weights 0
joy         6 + 12                          AU6 0.70 cheekSquint_L/R; AU12 0.85 mouthSmile_L/R
sadness     1 + 4 + 15                      AU1 0.85 browInnerUp_L/R; AU4 0.35 browDown_L/R;
                                            AU15 0.80 mouthFrown_L/R
surprise    1 + 2 + 5 + 26                  AU1 0.80 browInnerUp; AU2 0.85 browOuterUp;
                                            AU5 0.70 eyeWide; AU26 0.45 jawOpen
fear        1 + 2 + 4 + 5 + 7 + 20 + 26     AU1 0.85 browInnerUp; AU2 0.45 browOuterUp;
                                            AU4 0.40 browDown; AU5 0.75 eyeWide;
                                            AU7 0.30 eyeSquint; AU20 0.75 mouthStretch;
                                            AU26 0.25 jawOpen
anger       4 + 5 + 7 + 23                  AU4 0.90 browDown; AU5 0.35 eyeWide;
                                            AU7 0.55 eyeSquint; AU23 0.70 mouthPress_L/R
disgust     9 + 15 + 16                     AU9 0.85 noseSneer_L/R; AU15 0.50 mouthFrown;
                                            AU16 0.45 mouthLowerDown_L/R
==========  ==============================  ===================================================

Two AUs are not in ICT's table and are substituted: **AU26 (jaw drop)** is ``jawOpen`` at a
partial weight (the README maps AU27 "mouth stretch", the full opening, to ``jawOpen``), and
**AU23 (lip tightener)** is ``mouthPress_L/R`` (AU24 lip pressor, the closest ARKit shape).

Per person (and scan) the intensities vary a little: one overall factor ~ U(0.8, 1.15) per
expression, a per-AU jitter ~ N(0, 0.06) and a left/right asymmetry ~ N(0, 0.04), clipped to [0, 1].
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from facereg.models.ict import FACS_TO_SHAPES

#: Expression names in dataset order.
EXPRESSIONS: tuple[str, ...] = ("neutral", "joy", "sadness", "surprise", "anger", "disgust", "fear")

#: Action units not in ICT's README table, and the ICT shapes used for them.
AU_SUBSTITUTES: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "AU23": ("mouthPress_L", "mouthPress_R"),   # lip tightener ~ lip pressor (AU24)
    "AU26": ("jawOpen",),                       # jaw drop = partial mouth stretch (AU27)
})

#: expression -> {AU: intensity in [0, 1]} (EMFACS prototypes; intensities are ours).
RECIPES: Mapping[str, Mapping[str, float]] = MappingProxyType({
    "neutral": MappingProxyType({}),
    "joy": MappingProxyType({"AU6": 0.70, "AU12": 0.85}),
    "sadness": MappingProxyType({"AU1": 0.85, "AU4": 0.35, "AU15": 0.80}),
    "surprise": MappingProxyType({"AU1": 0.80, "AU2": 0.85, "AU5": 0.70, "AU26": 0.45}),
    "anger": MappingProxyType({"AU4": 0.90, "AU5": 0.35, "AU7": 0.55, "AU23": 0.70}),
    "disgust": MappingProxyType({"AU9": 0.85, "AU15": 0.50, "AU16": 0.45}),
    "fear": MappingProxyType({"AU1": 0.85, "AU2": 0.45, "AU4": 0.40, "AU5": 0.75, "AU7": 0.30,
                              "AU20": 0.75, "AU26": 0.25}),
})


def au_shapes(au: str) -> tuple[str, ...]:
    """The ICT shapes of one action unit (README table, then :data:`AU_SUBSTITUTES`)."""
    shapes = FACS_TO_SHAPES.get(au) or AU_SUBSTITUTES.get(au)
    if shapes is None:
        raise ValueError(f"no ICT shapes for action unit {au!r}")
    return shapes


def expression_shape_weights(expression: str, *, rng: np.random.Generator | int | None = None,
                             variation: float = 1.0) -> dict[str, float]:
    """ICT shape weights (name -> weight in [0, 1]) for one expression of one person.

    Parameters
    ----------
    expression : str
        One of :data:`EXPRESSIONS`.
    rng : Generator, int or None
        Draws the per-person intensity variation.
    variation : float
        Scales the variation (0: the recipe exactly).
    """
    if expression not in RECIPES:
        raise ValueError(f"unknown expression {expression!r}; use one of {list(EXPRESSIONS)}")
    rng = np.random.default_rng(rng)
    overall = 1.0 + variation * (rng.uniform(0.8, 1.15) - 1.0)
    weights: dict[str, float] = {}
    for au, intensity in RECIPES[expression].items():
        level = intensity * overall + variation * rng.normal(0.0, 0.06)
        shapes = au_shapes(au)
        asymmetry = variation * rng.normal(0.0, 0.04)
        for shape in shapes:
            side = 1.0 if shape.endswith("_L") else -1.0 if shape.endswith("_R") else 0.0
            value = float(np.clip(level + side * asymmetry, 0.0, 1.0))
            weights[shape] = max(weights.get(shape, 0.0), value)
    return weights


def recipe_table() -> list[dict]:
    """The recipe as rows {expression, au, intensity, shapes} (for the manifest and docs)."""
    return [{"expression": e, "au": au, "intensity": level, "shapes": list(au_shapes(au))}
            for e in EXPRESSIONS for au, level in RECIPES[e].items()]
