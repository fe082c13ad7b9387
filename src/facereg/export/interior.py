"""Append the inner-mouth surface (:mod:`facereg.registration.interior`) to exported faces.

:func:`with_interior` takes ``write_glb`` keyword arguments of a registered face (its vertices in
the shared topology of a shipped base) and returns them with the mouth bag appended: its vertices
(``weights @ vertices``), triangles, morph-target displacements (``weights @ displacement``, so the
bag follows every target and frame), and its shading: with a texture, two dark-red texels painted
into the texture's empty margin (the shared UV layout leaves 2 % free at each side) and the bag's
UVs pointing at them (lighter near the lips, darker at the back); with vertex colours, the same
colours per vertex. Arguments of a mesh that is not a registered face come back unchanged.

The function lives in :mod:`facereg.registration.interior` (next to the bag it attaches) so that the
renderer's picture sheets, below this layer, show the same closed mouths as the exports.
"""

from facereg.registration.interior import MOUTH_DARK, MOUTH_LIGHT, with_interior

__all__ = ["MOUTH_DARK", "MOUTH_LIGHT", "with_interior"]
