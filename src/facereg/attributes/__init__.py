"""Per-vertex appearance attributes: colour (mu_UV) and robust curvature with HK classes (mu_HK)."""

from facereg.attributes.color import vertex_colors
from facereg.attributes.curvature import Curvatures, hk_attribute, hk_classes, principal_curvatures

__all__ = ["Curvatures", "hk_attribute", "hk_classes", "principal_curvatures", "vertex_colors"]
