"""Exports for animated faces: glTF 2.0 binaries with morph targets and animation, OBJ sequences."""

from facereg.export.gltf import GlbInfo, GlbMorphs, read_glb_morphs, split_uv_seams, write_glb
from facereg.export.obj_sequence import write_obj_sequence

__all__ = ["GlbInfo", "GlbMorphs", "read_glb_morphs", "split_uv_seams", "write_glb", "write_obj_sequence"]
