"""How well MPEG-4 FAPs reproduce real expressions: the fit-error table (``facereg evaluate mpeg4``).

For each subject and expression: fit FAP values to the expression against the subject's neutral face
(:func:`facereg.mpeg4.animate.fit_faps`: rigid alignment, then bounded least squares over the FAP
basis) and report the per-vertex error (mm) of the fitted face against the expression - RMS, mean and
95th percentile - next to the no-motion baseline (the neutral face itself against the expression).
Errors are measured over the face (vertices of the triangles covered by the base model), not the
back of the head or the neck.

Data: a registered dataset folder (:func:`facereg.registration.dataset.open_registered`: the
scans' own registrations, landmarks = the first 68 base points), or a synthetic scan database
(:mod:`facereg.datasets.synth`), using its ground-truth dense correspondence (each scan's
ICT-FaceKit instance, ``gt.npz`` ``ict_vertices``) as the "registered" faces; without a database, ICT-FaceKit instances of random identities with the synth expression
weights of :data:`ICT_EXPRESSIONS`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from facereg.errors import DatasetError
from facereg.mpeg4.animate import fit_basis, fit_faps
from facereg.mpeg4.face import face_from_mesh

_PARTS = ("face", "head_neck")


def _both(prefix: str, weight: float) -> dict[str, float]:
    return {f"{prefix}_L": weight, f"{prefix}_R": weight}


#: ICT-FaceKit shape weights of the six expressions for the no-database fallback (close to the synth
#: recipes of :mod:`facereg.datasets.expressions`, without their per-person variation).
ICT_EXPRESSIONS = {
    "joy": {**_both("cheekSquint", 0.7), **_both("mouthSmile", 0.85)},
    "sadness": {**_both("browInnerUp", 0.85), **_both("browDown", 0.35), **_both("mouthFrown", 0.8)},
    "surprise": {**_both("browInnerUp", 0.8), **_both("browOuterUp", 0.85), **_both("eyeWide", 0.7),
                 "jawOpen": 0.45},
    "anger": {**_both("browDown", 0.9), **_both("eyeWide", 0.35), **_both("eyeSquint", 0.55),
              **_both("mouthPress", 0.7)},
    "disgust": {**_both("noseSneer", 0.85), **_both("mouthFrown", 0.5), **_both("mouthLowerDown", 0.45)},
    "fear": {**_both("browInnerUp", 0.85), **_both("browOuterUp", 0.45), **_both("browDown", 0.4),
             **_both("eyeWide", 0.75), **_both("eyeSquint", 0.3), **_both("mouthStretch", 0.75), "jawOpen": 0.25},
}


def _face_vertex_mask(face) -> np.ndarray:
    mask = np.zeros(face.vertex_count, dtype=bool)
    mask[face.faces[face.face_label >= 0].ravel()] = True
    return mask


def _stats(errors: np.ndarray) -> dict:
    return {"rms_mm": float(np.sqrt(np.mean(errors ** 2))), "mean_mm": float(errors.mean()),
            "p95_mm": float(np.quantile(errors, 0.95))}


def _row(subject: str, expression: str, neutral_face, expression_vertices, basis=None) -> dict:
    mask = _face_vertex_mask(neutral_face)
    fit = fit_faps(expression_vertices, neutral_face, vertex_mask=mask, basis=basis)
    fitted = np.linalg.norm(fit.fitted - fit.aligned, axis=1)[mask]
    baseline = np.linalg.norm(neutral_face.vertices - fit.aligned, axis=1)[mask]
    used = {int(n) + 1: round(float(v)) for n, v in enumerate(fit.values) if abs(v) >= 0.5}
    return {"subject": subject, "expression": expression, "fit": _stats(fitted), "baseline": _stats(baseline),
            "faps_used": len(used), "faps": used}


def evaluate_mpeg4(dataset: Path | str | None = None, *, subjects: int | None = None,
                   expressions: tuple[str, ...] | None = None, rng: int = 0) -> dict:
    """The fit-error table.

    Parameters
    ----------
    dataset : path, optional
        A registered dataset folder (has ``topology.npz``; ibug68 base) or a synthetic scan database
        folder; None uses ICT-FaceKit instances.
    subjects : int, optional
        Use the first `subjects` subjects (default: all of the database, or 3 ICT identities).
    expressions : tuple of str, optional
        Expressions to fit (default: every non-neutral one).

    Returns
    -------
    dict
        ``rows``: one per (subject, expression) with fit and baseline RMS / mean / p95 mm and the FAPs;
        ``summary``: per expression the means over subjects; ``source``.
    """
    from facereg.models.ict import load_ict

    model = load_ict()
    kept = model.part_vertex_index(list(_PARTS))
    landmark_index = np.searchsorted(kept, model.landmark_vertices())
    template = model.instance_mesh(parts=list(_PARTS))
    rows = []
    if dataset is not None and (Path(dataset) / "topology.npz").is_file():
        from facereg.mesh import FaceMesh
        from facereg.registration.dataset import open_registered

        data = open_registered(dataset)
        topology = data.topology
        names = data.subjects[:subjects] if subjects else data.subjects
        wanted = [e for e in (expressions or data.expressions) if e != "neutral"]
        source = f"registered dataset {Path(dataset)}"
        for subject in names:
            if not data.has(subject, "neutral"):
                continue
            neutral = data.vertices(subject, "neutral")
            face = face_from_mesh(FaceMesh(neutral, topology.faces), neutral[:68],
                                  face_parent=topology.face_parent)
            basis = fit_basis(face)
            for expression in wanted:
                if data.has(subject, expression):
                    rows.append(_row(subject, expression, face, data.vertices(subject, expression), basis))
    elif dataset is not None:
        # the synth database layout (facereg.datasets.synth, a higher layer, read as files here)
        root = Path(dataset)
        try:
            manifest = json.loads((root / "manifest.json").read_text())
            names, all_expressions = list(manifest["subjects"]), list(manifest["expressions"])
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise DatasetError(f"not a synthetic scan database or registered dataset ({exc})", path=root) from None
        names = names[:subjects] if subjects else names
        wanted = [e for e in (expressions or all_expressions) if e != "neutral" and e in all_expressions]
        source = f"synth database {root} (ground-truth ICT correspondence)"

        def truth(subject: str, expression: str) -> np.ndarray:
            path = root / subject / f"{expression}.gt.npz"
            if not path.is_file():
                raise DatasetError("ground truth file missing; regenerate the dataset", path=path)
            with np.load(path, allow_pickle=False) as data:
                return np.asarray(data["ict_vertices"])[kept]

        for subject in names:
            neutral = truth(subject, "neutral")
            face = face_from_mesh(template.with_vertices(neutral), neutral[landmark_index])
            basis = fit_basis(face)
            for expression in wanted:
                rows.append(_row(subject, expression, face, truth(subject, expression), basis))
    else:
        generator = np.random.default_rng(rng)
        wanted = [e for e in (expressions or tuple(ICT_EXPRESSIONS)) if e != "neutral"]
        source = "ICT-FaceKit instances (random identities, ICT_EXPRESSIONS shape weights)"
        for index in range(subjects or 3):
            identity = model.random_identity_weights(generator)
            neutral = model.instance(identity)[kept]
            face = face_from_mesh(template.with_vertices(neutral), neutral[landmark_index])
            basis = fit_basis(face)
            for expression in wanted:
                if expression not in ICT_EXPRESSIONS:
                    raise DatasetError(f"no ICT recipe for {expression!r}; use {', '.join(ICT_EXPRESSIONS)}")
                weights = ICT_EXPRESSIONS[expression]
                rows.append(_row(f"ict{index:02d}", expression, face, model.instance(identity, weights)[kept],
                                 basis))
    summary = {}
    for expression in dict.fromkeys(row["expression"] for row in rows):
        chosen = [row for row in rows if row["expression"] == expression]
        summary[expression] = {kind: {key: float(np.mean([row[kind][key] for row in chosen]))
                                      for key in ("rms_mm", "mean_mm", "p95_mm")}
                               for kind in ("fit", "baseline")}
    return {"source": source, "rows": rows, "summary": summary}


def format_table(result: dict) -> str:
    """The summary as a plain-text table (mm)."""
    lines = [f"MPEG-4 FAP fit error ({result['source']}), mm over the face",
             f"{'expression':<10} {'fit RMS':>8} {'mean':>6} {'p95':>6}   "
             f"{'no motion RMS':>13} {'mean':>6} {'p95':>6}"]
    for expression, stats in result["summary"].items():
        fit, base = stats["fit"], stats["baseline"]
        lines.append(f"{expression:<10} {fit['rms_mm']:8.2f} {fit['mean_mm']:6.2f} {fit['p95_mm']:6.2f}   "
                     f"{base['rms_mm']:13.2f} {base['mean_mm']:6.2f} {base['p95_mm']:6.2f}")
    return "\n".join(lines)
