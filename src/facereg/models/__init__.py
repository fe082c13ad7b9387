"""Face models facereg builds on: the ICT-FaceKit Face Model Light (:mod:`facereg.models.ict`)."""

from facereg.models.ict import FACS_TO_SHAPES, IctModel, load_ict

__all__ = ["FACS_TO_SHAPES", "IctModel", "load_ict"]
