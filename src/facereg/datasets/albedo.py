"""Procedural skin albedo for a synthetic person, painted in ICT-FaceKit's UV space.

The face tile (u in [0, 1]) is a frontal unwrap, so features are placed from the UVs of the
iBUG landmark vertices: brows along landmarks 17-26, lips inside the outer lip contour 48-59, a
lash line along the eye contours 36-47, nostril shadows beside the nose base 31-35. On top of a
per-person skin tone (light to dark) come low-frequency blotches, cheek redness, freckles and
moles, and pore-scale noise, so that the photo has colour and corners (Shi-Tomasi) like a real one.
The other parts (sclera, iris, teeth, gums, mouth) get per-part colours (:class:`Albedo`).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

#: Skin tones (linear RGB in [0, 1]) from light to dark; a person's tone interpolates them.
_SKIN_TONES = np.array([[0.96, 0.80, 0.70], [0.90, 0.70, 0.57], [0.78, 0.57, 0.43],
                        [0.60, 0.42, 0.30], [0.40, 0.27, 0.19]])
_HAIR = np.array([[0.05, 0.04, 0.03], [0.20, 0.13, 0.08], [0.38, 0.26, 0.16], [0.55, 0.42, 0.28]])
#: Clothing colours (linear RGB) for the torso proxy of the head-and-shoulders framing.
_CLOTH = np.array([[0.10, 0.12, 0.20], [0.55, 0.55, 0.58], [0.80, 0.80, 0.78], [0.35, 0.08, 0.08],
                   [0.12, 0.25, 0.15], [0.05, 0.05, 0.05], [0.40, 0.50, 0.70]])
_IRIS = np.array([[0.30, 0.18, 0.08], [0.18, 0.10, 0.05], [0.25, 0.40, 0.60], [0.30, 0.45, 0.30],
                  [0.45, 0.35, 0.18]])


class Albedo(NamedTuple):
    """A person's colours: the face tile and per-part colours (RGB floats in [0, 1])."""
    face: NDArray[np.uint8]          # (s, s, 3) face tile, row 0 = v 1 (OBJ convention)
    iris: NDArray[np.float64]        # (3,)
    sclera: NDArray[np.float64]      # (3,)
    teeth: NDArray[np.float64]       # (3,)
    gums: NDArray[np.float64]        # (3,)
    mouth: NDArray[np.float64]       # (3,) mouth socket / eye socket interior
    skin: NDArray[np.float64]        # (3,) base skin tone (head and neck)


def _noise(rng: np.random.Generator, size: int, scale: float) -> NDArray[np.float64]:
    """Smooth noise (size, size) with features of ~`scale` pixels, unit standard deviation."""
    coarse = max(2, int(round(size / scale)))
    field = rng.normal(size=(coarse, coarse)).astype(np.float32)
    field = cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC)
    field = cv2.GaussianBlur(field, (0, 0), sigmaX=max(0.5, scale / 4))
    field -= field.mean()
    return field / (field.std() + 1e-9)


def _pixels(uv: NDArray, size: int) -> NDArray[np.float64]:
    """UVs (k, 2) -> pixel coordinates (k, 2) (x right, y down) in a size x size tile."""
    return np.stack([uv[:, 0] * size, (1.0 - uv[:, 1]) * size], axis=1)


def face_landmark_uv(model) -> NDArray[np.float64]:
    """(68, 2) face-tile UVs of the iBUG-68 landmark vertices of the ICT model."""
    lm = model.landmark_vertices()
    corners = model.faces.ravel()
    corner_uv = model.uv[model.face_uv.ravel()]
    on_face = corner_uv[:, 0] < 1.0
    vertex_uv = np.full((model.vertex_count, 2), np.nan)
    vertex_uv[corners[on_face]] = corner_uv[on_face]
    return vertex_uv[lm]


def paint_albedo(model, *, rng: np.random.Generator | int | None = None, size: int = 1024,
                 landmark_uv: NDArray | None = None) -> Albedo:
    """Paint one random person's albedo.

    Parameters
    ----------
    model : IctModel
        For the landmark UVs (or pass `landmark_uv`).
    rng : Generator, int or None
    size : int
        Side of the face tile in pixels (1024: about 0.23 mm per pixel on the face).
    landmark_uv : (68, 2) float, optional
        :func:`face_landmark_uv` of the model, if already computed.
    """
    rng = np.random.default_rng(rng)
    s = size
    k = s / 1024.0                                    # pixel sizes below are for a 1024 tile
    points = _pixels(face_landmark_uv(model) if landmark_uv is None else landmark_uv, s)

    tone_t = rng.uniform(0.0, 1.0) ** 1.2 * (len(_SKIN_TONES) - 1)
    i0 = int(min(np.floor(tone_t), len(_SKIN_TONES) - 2))
    tone = _SKIN_TONES[i0] * (1 - (tone_t - i0)) + _SKIN_TONES[i0 + 1] * (tone_t - i0)
    tone = np.clip(tone * rng.uniform(0.95, 1.05, size=3), 0, 1)
    image = np.ones((s, s, 3), np.float32) * tone.astype(np.float32)

    # low-frequency blotches and tint, fine pores
    image *= (1.0 + 0.04 * _noise(rng, s, 90 * k) + 0.02 * _noise(rng, s, 20 * k))[:, :, None]
    red = 0.012 * _noise(rng, s, 40 * k)
    image[:, :, 0] *= 1.0 + red
    image[:, :, 2] *= 1.0 - red
    image *= (1.0 + 0.035 * _noise(rng, s, 2.5 * k))[:, :, None]

    def blob_mask(centres, radii, blur):
        mask = np.zeros((s, s), np.float32)
        for (x, y), r in zip(centres, radii):
            cv2.circle(mask, (int(round(x)), int(round(y))), max(1, int(round(r))), 1.0, -1,
                       lineType=cv2.LINE_AA)
        return cv2.GaussianBlur(mask, (0, 0), blur) if blur > 0 else mask

    # cheek redness between the eye bottoms and the mouth corners
    cheeks = np.array([0.5 * (points[41] + points[48]) + [-40 * k, 0],
                       0.5 * (points[46] + points[54]) + [40 * k, 0]])
    flush = blob_mask(cheeks, [70 * k] * 2, 45 * k) * rng.uniform(0.05, 0.18)
    image *= 1.0 - flush[:, :, None] * np.array([0.0, 0.5, 0.45], np.float32)

    # freckles and moles (darker, browner spots)
    count = int(rng.integers(30, 400))
    spots = np.column_stack([rng.uniform(0.1, 0.9, count), rng.uniform(0.15, 0.85, count)]) * s
    freckles = blob_mask(spots, rng.uniform(1.5, 4.0, count) * k, 0.8 * k) * rng.uniform(0.1, 0.3)
    moles = blob_mask(rng.uniform(0.2, 0.8, (int(rng.integers(1, 6)), 2)) * s,
                      rng.uniform(3.0, 7.0, 6) * k, 1.0 * k) * 0.55
    spot = np.clip(freckles + moles, 0, 0.7)
    image *= 1.0 - spot[:, :, None] * np.array([0.35, 0.5, 0.6], np.float32)

    # eye surroundings slightly darker, then the lash line along the eye contours
    eyes = np.zeros((s, s), np.float32)
    for ring in (points[36:42], points[42:48]):
        cv2.fillPoly(eyes, [np.round(ring * 4).astype(np.int32)], 1.0, lineType=cv2.LINE_AA, shift=2)
    socket = cv2.GaussianBlur(cv2.dilate(eyes, np.ones((int(30 * k) | 1,) * 2, np.uint8)), (0, 0), 14 * k)
    image *= (1.0 - 0.15 * socket)[:, :, None]
    lash = np.zeros((s, s), np.float32)
    for ring, upper in ((points[36:42], points[36:40]), (points[42:48], points[42:46])):
        cv2.polylines(lash, [np.round(ring * 4).astype(np.int32)], True, 0.55, int(round(3 * k)) + 1,
                      lineType=cv2.LINE_AA, shift=2)
        cv2.polylines(lash, [np.round(upper * 4).astype(np.int32)], False, 1.0, int(round(6 * k)) + 1,
                      lineType=cv2.LINE_AA, shift=2)
    lash = cv2.GaussianBlur(lash, (0, 0), 1.2 * k)
    hair = _HAIR[rng.integers(len(_HAIR))] * rng.uniform(0.8, 1.1)
    image = image * (1 - 0.9 * lash[:, :, None]) + 0.9 * lash[:, :, None] * (hair * 0.5).astype(np.float32)

    # brows: thick strokes under the brow landmarks, tapering outwards, with hair texture
    brows = np.zeros((s, s), np.float32)
    thickness = rng.uniform(0.8, 1.3)
    for line in (points[17:22], points[22:27][::-1]):        # outer -> inner for both brows
        line = line + [0, 9 * k]
        for j in range(4):
            width = (14 + 9 * j) * k * thickness
            cv2.line(brows, tuple(np.round(line[j]).astype(int)), tuple(np.round(line[j + 1]).astype(int)),
                     1.0, max(1, int(round(width))), lineType=cv2.LINE_AA)
    strands = np.clip(0.6 + 0.6 * cv2.GaussianBlur(rng.normal(size=(s, s)).astype(np.float32), (0, 0),
                                                    sigmaX=3.0 * k, sigmaY=0.7 * k), 0, 1)
    brows = cv2.GaussianBlur(brows, (0, 0), 4 * k) * strands * rng.uniform(0.65, 0.95)
    image = image * (1 - brows[:, :, None]) + brows[:, :, None] * hair.astype(np.float32)

    # lips: the outer lip contour filled, redder and darker than the skin, soft border
    lips = np.zeros((s, s), np.float32)
    cv2.fillPoly(lips, [np.round(points[48:60] * 4).astype(np.int32)], 1.0, lineType=cv2.LINE_AA, shift=2)
    lips = cv2.GaussianBlur(lips, (0, 0), 3 * k)
    lip_colour = np.clip(tone * np.array([0.85, 0.52, 0.55]) * rng.uniform(0.8, 1.05)
                         + np.array([0.08, 0.0, 0.02]), 0, 1)
    lip_detail = (1.0 + 0.06 * _noise(rng, s, 4 * k))[:, :, None]
    image = image * (1 - lips[:, :, None]) + lips[:, :, None] * (lip_colour * lip_detail).astype(np.float32)

    # nostril shadows beside the nose base
    nostrils = np.array([0.5 * (points[31] + points[32]), 0.5 * (points[34] + points[35])]) + [0, -6 * k]
    shade = blob_mask(nostrils, [11 * k] * 2, 4 * k)
    image *= (1.0 - 0.7 * shade)[:, :, None]

    face = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
    return Albedo(
        face=face,
        iris=np.clip(_IRIS[rng.integers(len(_IRIS))] * rng.uniform(0.8, 1.2), 0, 1),
        sclera=np.array([0.90, 0.88, 0.84]) * rng.uniform(0.92, 1.0),
        teeth=np.array([0.88, 0.85, 0.75]) * rng.uniform(0.85, 1.0),
        gums=np.array([0.70, 0.33, 0.33]),
        mouth=np.array([0.30, 0.10, 0.10]),
        skin=tone,
    )


def hair_colour(rng: np.random.Generator) -> NDArray[np.float64]:
    """(3,) linear RGB of a person's scalp hair (the brow palette, a little varied)."""
    return _HAIR[rng.integers(len(_HAIR))] * rng.uniform(0.8, 1.1)


def cloth_colour(rng: np.random.Generator) -> NDArray[np.float64]:
    """(3,) linear RGB of a person's shirt (torso proxy)."""
    return np.clip(_CLOTH[rng.integers(len(_CLOTH))] * rng.uniform(0.85, 1.15), 0.0, 1.0)
