"""Animation of registered faces (paper section IV): interpolation, expression transfer, caricature.

Everything works on registered meshes in one shared topology: plain (n, 3) vertex arrays in mm per
pose and one (m, 3) face array; row i of every array is the same facial point.

* :mod:`~facereg.animation.person`: a person's registered expressions (registered dataset or OBJ
  files with their ``.reg.npz`` sidecars) and their displacement matrices.
* :mod:`~facereg.animation.reliability`: which vertices carry motion (status flags), alignment
  weights, harmonic fill of the displacements of vertices off the scan.
* :mod:`~facereg.animation.align`: robust rigid alignment of each expression to its neutral on the
  stable region (forehead, nose bridge, upper head), IRLS with Tukey or Huber weights.
* :mod:`~facereg.animation.interpolate`: displacement matrices ``M^k = V_k - V_0``, keyframe
  weights, frames, and :class:`MorphAnimation` (what a glTF with morph targets stores).
* :mod:`~facereg.animation.transfer`: plain, scaled and deformation transfer (Sumner & Popovic 2004).
* :mod:`~facereg.animation.caricature`: mean face and exaggeration of a person's difference from it.
* :mod:`~facereg.animation.evaluate`: transfer error against real registered expressions.
* :mod:`~facereg.animation.rig`: an ARKit blendshape rig for any registered neutral (ICT-FaceKit's
  shapes by deformation transfer); :mod:`~facereg.animation.arkit`: ARKit's 52 names and takes
  (Live Link Face CSV, JSON frames).

The high-level functions (:func:`animate_person`, :func:`transfer_expressions`,
:func:`transfer_person`, :func:`caricature`) return arrays; writing a GLB is the export layer's job
(``facereg.export.gltf.write_glb(path, **animation.glb_arguments())``), as the import-layer contract
puts ``facereg.export`` above ``facereg.animation``.
"""

from facereg.animation.arkit import ARKIT_NAMES, Take, read_take, resample_take
from facereg.animation.align import (AlignedExpressions, RigidFit, align_expressions, robust_rigid_fit,
                                     stable_mask_from_base, stable_vertex_mask)
from facereg.animation.caricature import (Caricature, MeanFace, caricature, caricature_animation, exaggerate,
                                          mean_face, mean_onto)
from facereg.animation.evaluate import TransferEvaluation, TransferRecord, evaluate_transfer
from facereg.animation.interpolate import (Keyframes, MorphAnimation, animate_person, default_sequence,
                                           displacement_matrices, frames_from_weights, sample_morph_animation,
                                           sequence_targets, sequence_weights)
from facereg.animation.person import (PersonExpressions, PersonMotion, person_from_dataset, person_from_files,
                                      person_motion)
from facereg.animation.reliability import HarmonicFill, fill_unreliable, reliable_vertices, vertex_weights
from facereg.animation.rig import Rig, build_rig, ict_shapes, rig_from_file, write_rig_objs
from facereg.animation.transfer import (METHODS, DeformationTransfer, deformation_gradients, face_size_ratio,
                                        neutral_similarity, transfer_displacements, transfer_expressions,
                                        transfer_motion, transfer_person, write_expression_objs)

__all__ = [
    "ARKIT_NAMES", "Rig", "Take", "build_rig", "ict_shapes", "read_take", "resample_take", "rig_from_file",
    "write_rig_objs",
    "AlignedExpressions", "Caricature", "DeformationTransfer", "HarmonicFill", "Keyframes", "METHODS", "MeanFace",
    "MorphAnimation", "PersonExpressions", "PersonMotion", "fill_unreliable", "person_from_dataset",
    "person_from_files", "person_motion", "reliable_vertices", "transfer_motion", "vertex_weights",
    "RigidFit", "TransferEvaluation", "TransferRecord", "align_expressions", "animate_person", "caricature",
    "caricature_animation", "default_sequence", "deformation_gradients", "displacement_matrices",
    "evaluate_transfer", "exaggerate", "face_size_ratio", "frames_from_weights", "mean_face", "mean_onto",
    "neutral_similarity", "robust_rigid_fit", "sample_morph_animation", "sequence_targets", "sequence_weights", "stable_mask_from_base",
    "stable_vertex_mask", "transfer_displacements", "transfer_expressions", "transfer_person",
    "write_expression_objs",
]
