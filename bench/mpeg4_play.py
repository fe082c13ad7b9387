"""Play every sample .fap on james (raw and registered), a registered synthetic face and an ICT face to
GLB and MP4, draw the figure-13 contact sheet and the fit-error table on a registered synthetic
database; writes bench/results/mpeg4.json (outputs under $FACEREG_CACHE/bench/mpeg4)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from facereg.export.animation import write_mpeg4_animation as write_animation
from facereg.mpeg4.animate import expression, mpeg4_play
from facereg.mpeg4.evaluate import evaluate_mpeg4, format_table
from facereg.mpeg4.face import ict_face, load_face
from facereg.paths import cache_dir
from facereg.render.raster import contact_sheet, fit_camera, render_mesh, save_png

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
NAMES = ("neutral", "joy", "sadness", "anger", "fear", "disgust", "surprise")


def sheet_row(face, size=300):
    frames = [face.vertices] + [expression(face, name) for name in NAMES[1:]]
    lm = face.landmarks
    camera = fit_camera(lm + 0.25 * (lm - lm.mean(axis=0)))
    mesh = face.mesh
    kw = ({"uv": mesh.uv, "face_uv": mesh.face_uv, "texture": mesh.texture}
          if mesh is not None and mesh.texture is not None else {})
    return [render_mesh(v, face.faces, camera=camera, size=size, **kw) for v in frames]


def synth_registered() -> Path:
    """A 3-person x 7-expression synthetic database, registered with its ground-truth landmarks (cached)."""
    from facereg.datasets.synth import synthesize_dataset
    from facereg.registration.dataset import register_dataset

    root = cache_dir() / "bench" / "mpeg4_synth"
    registered = cache_dir() / "bench" / "mpeg4_synth_registered"
    if not (root / "manifest.json").is_file():
        synthesize_dataset(root, subjects=3, seed=0, workers=2, progress=False, preview=False)
    if not (registered / "manifest.json").is_file():
        register_dataset(root, registered, landmarks="truth", base="ibug68", levels=4, workers=2)
    return registered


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
    except Exception as exc:   # the bench still runs without the sample's registration
        print(f"registration unavailable: {exc}")
    registered = synth_registered()
    faces["synth_registered"] = load_face(registered / "s00" / "neutral.obj")
    sheet = contact_sheet([sheet_row(f) for f in faces.values()], col_labels=list(NAMES),
                          row_labels=list(faces))
    save_png(out / "figure13_expressions.png", sheet)
    runs = []
    for path in sorted((SHARED / "mpeg4-fap-samples").glob("*/*.fap")):
        for face_name, face in faces.items():
            start = time.perf_counter()
            result = mpeg4_play(path, face=face)
            play_seconds = round(time.perf_counter() - start, 2)
            for suffix in (".glb", ".mp4") if mp4 else (".glb",):
                start = time.perf_counter()
                written = write_animation(out / f"{face_name}_{path.parent.name}_{path.stem}{suffix}", result,
                                          size=320)
                runs.append({"file": f"{path.parent.name}/{path.name}", "face": face_name, "output": suffix,
                             "frames": result.frame_count, "targets": len(result.targets),
                             "unsupported": list(result.unsupported),
                             "bytes": written.stat().st_size, "play_seconds": play_seconds,
                             "seconds": round(time.perf_counter() - start, 2)})   # writing only
                print(runs[-1], flush=True)
    tables = [evaluate_mpeg4(None), evaluate_mpeg4(registered)]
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
