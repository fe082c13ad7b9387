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

#: Convenient named points (iBUG indices) used across the pipeline.
IBUG_OUTER_EYE_CORNERS = (36, 45)
IBUG_MOUTH_CORNERS = (48, 54)
IBUG_NOSE_TIP = 30
IBUG_CHIN = 8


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
