"""Dense registration: base triangulations over landmarks, subdivision and normal projection.

Paper Sec. III-B (after Guskov et al. 2000 and Golovinskiy et al. 2006): a base triangulation of the
landmarks (plus a few derived points) is placed on the scan and subdivided; every new vertex is
projected onto the raw scan along the normal. Every scan registered with the same base and levels
shares one topology (:func:`subdivide`), so vertex i is the same facial point in all of them.
"""

from facereg.registration.base import BaseModel, base_for_landmarks, load_base, save_base
from facereg.registration.subdivide import (BASE, FALLBACK, OUTSIDE, PROJECTED, Registration, Topology,
                                            register, subdivide)

__all__ = ["BaseModel", "load_base", "save_base", "base_for_landmarks", "Topology", "Registration",
           "subdivide", "register", "PROJECTED", "FALLBACK", "OUTSIDE", "BASE"]
