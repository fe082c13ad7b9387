"""Landmark schemes with stable names: iBUG-68 and facereg's default 48-point scheme.

Left and right are the subject's own (iBUG's 'left eye' 36-41 is the subject's right eye).
"""

from __future__ import annotations

from typing import NamedTuple


def _ibug68_names() -> tuple[str, ...]:
    names = [f"jaw_{i:02d}" for i in range(17)]
    names += [f"brow_right_{i}" for i in range(5)] + [f"brow_left_{i}" for i in range(5)]
    names += [f"nose_bridge_{i}" for i in range(4)] + [f"nose_base_{i}" for i in range(5)]
    names += [f"eye_right_{i}" for i in range(6)] + [f"eye_left_{i}" for i in range(6)]
    names += [f"lip_outer_{i:02d}" for i in range(12)] + [f"lip_inner_{i}" for i in range(8)]
    return tuple(names)


IBUG68_NAMES = _ibug68_names()

#: iBUG indices of the default 48-point scheme: jaw (every other point), brows, five nose points,
#: eyes and outer lips.
FACEREG48_IBUG = tuple(list(range(0, 17, 2)) + list(range(17, 27)) + [27, 30, 31, 33, 35]
                       + list(range(36, 48)) + list(range(48, 60)))


class Scheme(NamedTuple):
    name: str
    names: tuple[str, ...]
    ibug_index: tuple[int, ...]   # iBUG-68 index of each landmark

    def index(self, name: str) -> int:
        return self.names.index(name)


SCHEMES: dict[str, Scheme] = {
    "ibug68": Scheme("ibug68", IBUG68_NAMES, tuple(range(68))),
    "facereg48": Scheme("facereg48", tuple(IBUG68_NAMES[i] for i in FACEREG48_IBUG), FACEREG48_IBUG),
}

def get_scheme(name: str) -> Scheme:
    """The scheme called `name` ('ibug68' or 'facereg48'); ValueError otherwise."""
    try:
        return SCHEMES[name]
    except KeyError:
        raise ValueError(f"unknown landmark scheme {name!r}; known: {', '.join(SCHEMES)}") from None


def scheme_for_count(count: int) -> Scheme | None:
    """The scheme with `count` landmarks, if exactly one has it."""
    matches = [s for s in SCHEMES.values() if len(s.names) == count]
    return matches[0] if len(matches) == 1 else None


def schematic_ibug68_mm():
    """(68, 2) frontal positions (mm, x toward the subject's left, y up) of a schematic face.

    Built from simple shapes (an elliptic jaw arc, arched brows, almond eyes, lip ellipses) with
    average adult proportions; not measured on any dataset. For plots, tests and default layouts.
    """
    import numpy as np

    t = np.linspace(0.0, np.pi, 17)
    jaw = np.column_stack([-72.0 * np.cos(t), 10.0 - 85.0 * np.sin(t)])
    brow_right = np.array([[-55, 38], [-46, 44], [-35, 46], [-23, 45], [-12, 41]], dtype=float)
    brow_left = brow_right[::-1] * [-1, 1]
    nose = np.array([[0, 28], [0, 18], [0, 8], [0, -2], [-16, -12], [-8, -15], [0, -17], [8, -15],
                     [16, -12]], dtype=float)
    eye_right = np.array([[-45, 22], [-38, 27], [-27, 27], [-18, 22], [-27, 18], [-38, 18]], dtype=float)
    eye_left = eye_right[[3, 2, 1, 0, 5, 4]] * [-1, 1]
    lips_outer = np.array([[-25, -40], [-16, -33], [-6, -30], [0, -31], [6, -30], [16, -33], [25, -40],
                           [16, -47], [6, -50], [0, -51], [-6, -50], [-16, -47]], dtype=float)
    lips_inner = np.array([[-21, -40], [-8, -37], [0, -37], [8, -37], [21, -40], [8, -43], [0, -43],
                           [-8, -43]], dtype=float)
    return np.vstack([jaw, brow_right, brow_left, nose, eye_right, eye_left, lips_outer, lips_inner])


def schematic_ibug68_3d_mm():
    """(68, 3) the schematic face of :func:`schematic_ibug68_mm` given depth (mm, +z forward).

    Depth is a formula, not a measurement: a head-width cylinder (z falls off as x^2 toward the
    ears), a jaw line from the chin back to the ears, the nose ridge rising to the tip, the lips a little proud of the cheeks. Upright: +y up,
    +x the subject's left. Used where a rough upright face is enough (the MPEG-4 frame's rotation).
    """
    import numpy as np

    flat = schematic_ibug68_mm()
    x, y = flat[:, 0], flat[:, 1]
    z = 28.0 - 70.0 * (x / 75.0) ** 2
    # The jaw line runs back from a chin below the lips to the ears.
    z[:17] = -55.0 + 65.0 * np.sin(np.linspace(0.0, np.pi, 17)) ** 2
    nose_ridge = np.arange(27, 31)
    z[nose_ridge] += 0.6 * (28.0 - y[nose_ridge])
    z[31:36] += 4.0
    z[48:68] += 5.0
    return np.column_stack([x, y, z])
