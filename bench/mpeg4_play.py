"""Play every sample .fap on james and an ICT face to GLB and MP4, draw the figure-13 contact sheet and
the fit-error table; writes bench/results/mpeg4.json (outputs under $FACEREG_CACHE/bench/mpeg4)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from facereg.export.gltf import write_glb
from facereg.mpeg4.animate import Mpeg4Animation, expression, mpeg4_play
from facereg.mpeg4.evaluate import evaluate_mpeg4, format_table
from facereg.mpeg4.face import ict_face, load_face
from facereg.paths import cache_dir
from facereg.render.raster import contact_sheet, fit_camera, render_mesh, render_sequence, save_png, write_video

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
NAMES = ("neutral", "joy", "sadness", "anger", "fear", "disgust", "surprise")


def write_animation(out: Path, animation: Mpeg4Animation, *, size: int = 512) -> Path:
    """The writer proposed for the CLI layer: .glb (morph targets + weights) or .mp4 (rendered)."""
    if out.suffix.lower() == ".glb":
        write_glb(out, vertices=animation.vertices, faces=animation.faces, morph_targets=animation.targets,
                  animation=(animation.times_s, animation.weights), name=animation.name,
                  animation_name=animation.name, **animation.texture)
    else:
        images = render_sequence(animation.frames(), animation.faces, size=size, **animation.texture)
        write_video(out, images, fps=animation.frame_rate)
    return out


def sheet_row(face, size=300):
    frames = [face.vertices] + [expression(face, name) for name in NAMES[1:]]
    lm = face.landmarks
    camera = fit_camera(lm + 0.25 * (lm - lm.mean(axis=0)))
    mesh = face.mesh
    kw = ({"uv": mesh.uv, "face_uv": mesh.face_uv, "texture": mesh.texture}
          if mesh is not None and mesh.texture is not None else {})
    return [render_mesh(v, face.faces, camera=camera, size=size, **kw) for v in frames]


def main(mp4: bool = True) -> None:
    out = cache_dir() / "bench" / "mpeg4"
    out.mkdir(parents=True, exist_ok=True)
    faces = {"james": load_face(SHARED / "menpo3d-sample" / "james.obj",
                                landmarks_path=SHARED / "menpo3d-sample" / "james.ljson"),
             "ict": ict_face()}
    try:   # james registered (ibug68 base, 3 levels): the registered path, regions from the topology
        from facereg.io import load_mesh
        from facereg.io.landmarks import read_landmarks
        from facereg.mpeg4.face import face_from_mesh
        from facereg.registration.subdivide import register

        scan = load_mesh(SHARED / "menpo3d-sample" / "james.obj")
        registration = register(scan, read_landmarks(SHARED / "menpo3d-sample" / "james.ljson"), levels=3)
        mesh = registration.to_mesh(scan)
        faces["james_registered"] = face_from_mesh(mesh, mesh.vertices[:68],
                                                   face_parent=registration.topology.face_parent)
    except Exception as exc:   # registration is developed in parallel: the bench still runs without it
        print(f"registration unavailable: {exc}")
    sheet = contact_sheet([sheet_row(f) for f in faces.values()], col_labels=list(NAMES),
                          row_labels=list(faces))
    save_png(out / "figure13_expressions.png", sheet)
    runs = []
    for path in sorted((SHARED / "mpeg4-fap-samples").glob("*/*.fap")):
        for face_name, face in faces.items():
            for suffix in (".glb", ".mp4") if mp4 else (".glb",):
                start = time.perf_counter()
                result = mpeg4_play(path, face=face)
                written = write_animation(out / f"{face_name}_{path.parent.name}_{path.stem}{suffix}", result,
                                          size=320)
                runs.append({"file": f"{path.parent.name}/{path.name}", "face": face_name, "output": suffix,
                             "frames": result.frame_count, "targets": len(result.targets),
                             "unsupported": list(result.unsupported),
                             "bytes": written.stat().st_size,
                             "seconds": round(time.perf_counter() - start, 2)})
                print(runs[-1], flush=True)
    tables = []
    synth = cache_dir() / "bench" / "synth_reg"
    tables.append(evaluate_mpeg4(synth if (synth / "manifest.json").is_file() else None))
    registered = cache_dir() / "bench" / "synth_registered"
    if (registered / "topology.npz").is_file():
        tables.append(evaluate_mpeg4(registered))
    for table in tables:
        print(format_table(table))
    results = {"faces": {k: {"vertices": f.vertex_count, "fapu_mm": f.fapu._asdict()} for k, f in faces.items()},
               "runs": runs, "fit_error": [{"source": t["source"], "summary": t["summary"],
                                            "rows": [{k: r[k] for k in ("subject", "expression", "fit", "baseline",
                                                                         "faps_used")} for r in t["rows"]]}
                                           for t in tables],
               "outputs": str(out)}
    Path(__file__).with_name("results").mkdir(exist_ok=True)
    (Path(__file__).with_name("results") / "mpeg4.json").write_text(json.dumps(results, indent=1, default=str))


if __name__ == "__main__":
    main(mp4="--no-mp4" not in sys.argv)
