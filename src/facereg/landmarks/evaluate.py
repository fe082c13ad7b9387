"""The paper's landmarking protocols (Sec. III-A.3, Tables II and III) on a synthetic scan database.

* **II, same person**: each subject's neutral scan (with its ground-truth landmarks) is the model,
  each of its six expressions the input.
* **III, different people**: for each expression, a fixed model person (the first subject) against
  every other subject showing the same expression.

Per cell: the mismatch rate (share of landmarks farther than 0.1 x the outer inter-ocular
distance, iBUG 36-45, of the true input landmarks, from the truth: the paper's "error"), the mean
error in mm and the NME (mean error / outer inter-ocular distance). Landmarks the virtual scanner
did not see (``visible`` false in the truth file) are left out of every statistic.

Run outcomes: a run is **catastrophic** when its NME exceeds 15 % (mean error over the visible
landmarks / the true outer-eye-corner distance, iBUG 36-45: about 14 mm for a 93 mm eye span, i.e.
the landmarks sit on the wrong part of the head, not a little off); **refused** when the landmarker
raised :class:`facereg.errors.UntrustedResultError` (it said it could not be trusted: honest), and
**failed** when it raised another :class:`facereg.errors.FaceRegError` or returned no finite
positions. Mismatch, mean error and NME are over the runs that returned landmarks (catastrophic ones
included); refused and failed runs are counted apart. On a widened database (framings, untextured
scans, wide poses: :mod:`facereg.datasets.synth`) :func:`breakdown` splits the figures per input
framing, per pose-difference bin (the angle of the relative rotation between the model's and the
input's head poses) and textured vs untextured input.

The database is read through its file layout (``manifest.json``, ``<subject>/<expr>.obj`` and
``.landmarks.json``), not through :mod:`facereg.datasets`, which sits above this layer.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.errors import DatasetError
from facereg.io import load_mesh
from facereg.io.landmarks import Landmarks, read_landmarks

#: The paper's mismatch rates (%), Tables II and III.
PAPER_TABLE_II = {"joy": 6.0, "sadness": 0.6, "surprise": 10.0, "anger": 3.0, "disgust": 3.0, "fear": 6.0}
PAPER_TABLE_III = {"neutral": 3.0, "joy": 4.0, "sadness": 5.0, "surprise": 9.0, "anger": 8.0,
                   "disgust": 7.0, "fear": 9.0}
MISMATCH_FRACTION_OF_IOD = 0.1
#: A run whose NME (mean error / outer-eye-corner distance) exceeds this is catastrophic.
CATASTROPHIC_NME = 0.15
#: Pose-difference bins (degrees of the model -> input relative rotation).
POSE_BINS = (0.0, 20.0, 40.0, 70.0, 180.0)
#: iBUG-68 landmark groups of the per-group real-case figures.
LANDMARK_GROUPS = {"jaw": np.arange(0, 17), "brows": np.arange(17, 27), "nose": np.arange(27, 36),
                   "eyes": np.arange(36, 48), "mouth": np.arange(48, 68)}


class PairResult(NamedTuple):
    protocol: str            # "II" or "III"
    expression: str
    model: str               # "s00/neutral"
    input: str
    errors_mm: NDArray       # (k,) nan where the truth landmark is not visible (all nan unless "ok")
    iod_mm: float
    seconds: float
    status: str = "ok"       # "ok", "refused" (UntrustedResultError), "failed"
    model_framing: str = "face"
    input_framing: str = "face"
    input_textured: bool = True
    pose_difference_deg: float = float("nan")
    message: str = ""

    @property
    def nme(self) -> float:
        e = self.errors_mm[np.isfinite(self.errors_mm)]
        return float(e.mean() / self.iod_mm) if self.status == "ok" and len(e) else float("nan")

    @property
    def catastrophic(self) -> bool:
        return self.status == "ok" and self.nme > CATASTROPHIC_NME


def _visible(landmarks: Landmarks) -> NDArray[np.bool_]:
    visible = landmarks.extras.get("visible")
    return np.ones(len(landmarks.names), bool) if visible is None else np.asarray(visible, dtype=bool)


def pair_errors(found: NDArray, truth: Landmarks) -> tuple[NDArray, float]:
    """Per-landmark error (k,) mm (nan where not visible) and the outer inter-ocular distance."""
    errors = np.linalg.norm(np.asarray(found) - truth.positions, axis=1)
    errors[~_visible(truth)] = np.nan
    iod = float(np.linalg.norm(truth.positions[36] - truth.positions[45]))
    return errors, iod


def cell_statistics(results: list[PairResult]) -> dict:
    """Mismatch rate (%), mean error (mm) and NME (%) over the pairs of one cell that returned
    landmarks; catastrophic (NME > 15 %), refused and failed runs in % of all the cell's pairs."""
    mismatched, total, error_sum, nme = 0, 0, 0.0, []
    pairs = len(results)
    outcome = {"catastrophic_pct": 100.0 * sum(r.catastrophic for r in results) / max(pairs, 1),
               "refused_pct": 100.0 * sum(r.status == "refused" for r in results) / max(pairs, 1),
               "failed_pct": 100.0 * sum(r.status == "failed" for r in results) / max(pairs, 1)}
    for r in results:
        if r.status != "ok":
            continue
        e = r.errors_mm[np.isfinite(r.errors_mm)]
        if not len(e):
            continue
        mismatched += int((e > MISMATCH_FRACTION_OF_IOD * r.iod_mm).sum())
        total += len(e)
        error_sum += float(e.sum())
        nme.append(float(e.mean() / r.iod_mm))
    return {"pairs": pairs, "mismatch_pct": 100.0 * mismatched / max(total, 1),
            "mean_error_mm": error_sum / max(total, 1), "nme_pct": 100.0 * float(np.mean(nme)) if nme else float("nan"),
            **outcome}


def _bin_label(low: float, high: float) -> str:
    return f"{low:g}-{high:g} deg"


def breakdown(results: list[PairResult]) -> dict:
    """:func:`cell_statistics` per input framing, per model -> input framing, per pose-difference
    bin (:data:`POSE_BINS`) and textured vs untextured input (empty groups left out)."""
    out: dict = {"all": cell_statistics(results)}
    groups = {"by_input_framing": lambda r: r.input_framing,
              "by_framing_pair": lambda r: f"{r.model_framing}->{r.input_framing}",
              "by_pose_difference": lambda r: next((_bin_label(lo, hi) for lo, hi in zip(POSE_BINS, POSE_BINS[1:])
                                                    if lo <= r.pose_difference_deg < hi), "unknown"),
              "by_input_texture": lambda r: "textured" if r.input_textured else "untextured"}
    for name, key in groups.items():
        keys = sorted({key(r) for r in results}, key=lambda k: (float(k.split("-")[0]) if k[0].isdigit() else 0.0, k))
        out[name] = {k: cell_statistics([r for r in results if key(r) == k]) for k in keys}
    return out


def breakdown_markdown(table: dict) -> str:
    """:func:`breakdown` as Markdown tables (runs, catastrophic/refused/failed %, mismatch, mean)."""
    lines = ["### Outcomes (catastrophic: NME > 15 % of the outer-eye-corner distance, iBUG 36-45)", "",
             "| group | pairs | catastrophic % | refused % | failed % | mismatch % | mean error mm | NME % |",
             "|---|---|---|---|---|---|---|---|"]

    def row(label, c):
        lines.append(f"| {label} | {c['pairs']} | {c['catastrophic_pct']:.1f} | {c['refused_pct']:.1f} | "
                     f"{c['failed_pct']:.1f} | {c['mismatch_pct']:.1f} | {c['mean_error_mm']:.2f} | "
                     f"{c['nme_pct']:.2f} |")

    row("all", table["all"])
    for name in ("by_input_framing", "by_pose_difference", "by_input_texture"):
        for key, cell in table.get(name, {}).items():
            row(f"{name[3:].replace('_', ' ')}: {key}", cell)
    return "\n".join(lines) + "\n"


def _open(dataset_dir: Path) -> tuple[list[str], list[str], dict]:
    path = dataset_dir / "manifest.json"
    if not path.is_file():
        raise DatasetError("no manifest.json: not a synthetic dataset (make one with facereg data synth)",
                           path=dataset_dir)
    manifest = json.loads(path.read_text(encoding="utf-8"))
    scans = {f"{s['subject']}/{s['expression']}": s for s in manifest.get("scans", [])}
    return list(manifest["subjects"]), list(manifest["expressions"]), scans


def _pose(dataset_dir: Path, key: tuple[str, str]) -> NDArray | None:
    path = dataset_dir / key[0] / f"{key[1]}.gt.npz"
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as data:
        return data["pose"][:3, :3] if "pose" in data.files else None


def rotation_angle_deg(a: NDArray, b: NDArray) -> float:
    """Angle (degrees) of the rotation taking (3, 3) rotation `a` to `b`."""
    cosine = (np.trace(b @ a.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def run_protocols(dataset_dir: Path | str, *, matcher=None, subjects: int | None = None,
                  protocols: tuple[str, ...] = ("II", "III"), model_subject: str | None = None,
                  progress=None, select=None) -> list[PairResult]:
    """Run protocols II and III; `matcher(model_mesh, model_lm, input_mesh) -> (k, 3)` positions.

    The default matcher is :func:`facereg.landmarks.match.match_landmarks`. `subjects` limits the
    people used (the first n). A matcher that raises :class:`facereg.errors.UntrustedResultError`
    gives a "refused" run, another :class:`facereg.errors.FaceRegError` or no finite position a
    "failed" one (errors all nan); the pair's framings, input texture and pose difference come from
    the manifest and the ground truth. `select(index, protocol, model, input) -> bool` keeps a
    subset of the pairs (index in the full job list; model and input as "s00/neutral").
    """
    from facereg.errors import FaceRegError, UntrustedResultError
    from facereg.landmarks.match import match_landmarks, require_plausible

    dataset_dir = Path(dataset_dir)
    names, expressions, summaries = _open(dataset_dir)
    names = names[:subjects] if subjects else names
    if matcher is None:
        def matcher(model_mesh, model_lm, input_mesh):   # as `facereg landmark`: implausible is refused
            return require_plausible(match_landmarks(model_mesh, model_lm, input_mesh)).landmarks.positions
    cache: dict = {}

    def scan(subject, expression):
        key = (subject, expression)
        if key not in cache:
            if len(cache) > 16:
                cache.pop(next(iter(cache)))
            stem = dataset_dir / subject / expression
            cache[key] = (load_mesh(stem.with_suffix(".obj"), unit="mm"),
                          read_landmarks(stem.parent / f"{expression}.landmarks.json", unit="mm"))
        return cache[key]

    jobs = []
    if "II" in protocols and "neutral" in expressions:
        jobs += [("II", e, (s, "neutral"), (s, e)) for s in names for e in expressions if e != "neutral"]
    if "III" in protocols:
        fixed = model_subject or names[0]
        jobs += [("III", e, (fixed, e), (s, e)) for e in expressions for s in names if s != fixed]
    if select is not None:
        jobs = [job for index, job in enumerate(jobs)
                if select(index, job[0], "/".join(job[2]), "/".join(job[3]))]
    results = []
    for protocol, expression, model_key, input_key in jobs:
        model_mesh, model_lm = scan(*model_key)
        input_mesh, truth = scan(*input_key)
        status, message = "ok", ""
        start = time.perf_counter()
        try:
            found = np.asarray(matcher(model_mesh, model_lm, input_mesh), dtype=np.float64)
        except UntrustedResultError as exc:
            status, message, found = "refused", str(exc), np.full(truth.positions.shape, np.nan)
        except FaceRegError as exc:
            status, message, found = "failed", str(exc), np.full(truth.positions.shape, np.nan)
        seconds = time.perf_counter() - start
        if status == "ok" and not np.isfinite(found).any():
            status = "failed"
        errors, iod = pair_errors(found, truth)
        model_info = summaries.get("/".join(model_key), {})
        input_info = summaries.get("/".join(input_key), {})
        poses = _pose(dataset_dir, model_key), _pose(dataset_dir, input_key)
        difference = rotation_angle_deg(*poses) if poses[0] is not None and poses[1] is not None else float("nan")
        results.append(PairResult(protocol, expression, "/".join(model_key), "/".join(input_key),
                                  errors, iod, seconds, status, model_info.get("framing", "face"),
                                  input_info.get("framing", "face"), bool(input_info.get("textured", True)),
                                  difference, message))
        if progress is not None:
            progress(results[-1])
    return results


def summary_table(results: list[PairResult]) -> dict:
    """{protocol: {expression: cell statistics + 'paper_pct'}}."""
    table: dict = {}
    for protocol, paper in (("II", PAPER_TABLE_II), ("III", PAPER_TABLE_III)):
        cells = {}
        for expression in paper:
            chosen = [r for r in results if r.protocol == protocol and r.expression == expression]
            if chosen:
                cells[expression] = {**cell_statistics(chosen), "paper_pct": paper[expression]}
        if cells:
            table[protocol] = cells
    return table


def markdown_table(table: dict) -> str:
    """The summary as Markdown: one row per protocol and measure, the paper's row beside it."""
    lines = []
    for protocol, title in (("II", "Table II: same person, neutral model -> expression"),
                            ("III", "Table III: different people, same expression")):
        cells = table.get(protocol)
        if not cells:
            continue
        expressions = list(cells)
        lines += [f"### {title}", "", "| | " + " | ".join(expressions) + " |",
                  "|---|" + "---|" * len(expressions)]
        lines.append("| paper mismatch % | " + " | ".join(f"{cells[e]['paper_pct']:g}" for e in expressions) + " |")
        lines.append("| ours mismatch % | " + " | ".join(f"{cells[e]['mismatch_pct']:.1f}" for e in expressions) + " |")
        lines.append("| ours mean error mm | " + " | ".join(f"{cells[e]['mean_error_mm']:.2f}" for e in expressions) + " |")
        lines.append("| ours NME % | " + " | ".join(f"{cells[e]['nme_pct']:.2f}" for e in expressions) + " |")
        lines.append("| pairs | " + " | ".join(str(cells[e]['pairs']) for e in expressions) + " |")
        lines.append("")
    if "outcomes" in table:
        lines.append(breakdown_markdown(table["outcomes"]))
    return "\n".join(lines)


def per_landmark_mean_errors(results: list[PairResult]) -> NDArray[np.float64]:
    """(k,) mean error per landmark (mm) over `results`, nan where it was never visible."""
    stacked = np.stack([r.errors_mm for r in results])
    seen = np.isfinite(stacked).sum(axis=0)
    return np.where(seen > 0, np.nansum(stacked, axis=0) / np.maximum(seen, 1), np.nan)


def landmark_error_plot(errors: NDArray, reference: Landmarks, path: Path | str, *, title: str = "",
                        label: str = "mean error (mm)") -> Path:
    """PNG of per-landmark `errors` (k,) mm (colour and size) on a frontal view of the iBUG-68
    `reference` landmarks, with the scheme's graph edges."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facereg.landmarks.graph import graph_edges

    errors = np.asarray(errors, dtype=np.float64)
    points = reference.positions - reference.positions.mean(axis=0)
    # Frontal view: the plane of the landmarks, x from the subject's right eye to the left one.
    right_to_left = points[45] - points[36]
    normal = np.linalg.svd(points, full_matrices=False)[2][2]
    up = np.cross(normal, right_to_left)
    if up @ (points[27] - points[8]) < 0:
        up = -up
    x = points @ (right_to_left / np.linalg.norm(right_to_left))
    y = points @ (up / np.linalg.norm(up))
    figure, axis = plt.subplots(figsize=(6, 7))
    for a, b in graph_edges(reference.names):
        axis.plot(x[[a, b]], y[[a, b]], color="0.8", lw=0.6, zorder=1)
    dots = axis.scatter(x, y, c=errors, s=20 + 12 * np.nan_to_num(errors), cmap="magma_r", zorder=2,
                        vmin=0, vmax=max(5.0, float(np.nanmax(errors))))
    figure.colorbar(dots, ax=axis, label=label)
    axis.set_aspect("equal")
    axis.set_title(title)
    axis.set_axis_off()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from facereg.io.atomic import atomic_output

    with atomic_output(path) as temporary:
        figure.savefig(temporary, dpi=110, bbox_inches="tight", format="png")
    plt.close(figure)
    return path


#: iBUG-68 indices without the jaw contour (0-16): the 51 inner points of the 300-W convention.
INNER_51 = np.arange(17, 68)


def real_case_errors(found: ArrayLike, truth: ArrayLike) -> dict:
    """Errors of iBUG-68 landmarks `found` (68, 3) mm on a real scan against its own annotation
    `truth` (68, 3) mm: all 68 and the 51 inner points (mean, median, mismatch %, NME %), and the
    jaw contour's distance from the true contour polyline (its points slide along the contour
    between annotation conventions, so their namesake distance overstates the error)."""
    found = np.asarray(found, dtype=np.float64).reshape(-1, 3)
    truth = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    if found.shape != (68, 3) or truth.shape != (68, 3):
        raise ValueError(f"real-case errors need iBUG-68 landmarks, got {len(found)} and {len(truth)}")
    errors = np.linalg.norm(found - truth, axis=1)
    iod = float(np.linalg.norm(truth[36] - truth[45]))
    bad = errors > MISMATCH_FRACTION_OF_IOD * iod
    steps = [a + np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a) / 0.25) + 1))[:, None] * (b - a)
             for a, b in zip(truth[:16], truth[1:17])]
    contour = np.concatenate(steps)
    to_contour = np.min(np.linalg.norm(found[:17, None] - contour[None], axis=2), axis=1)
    return {"mean_error_mm": float(errors.mean()), "median_error_mm": float(np.median(errors)),
            "mismatch_pct": float(100 * bad.mean()), "nme_pct": float(100 * errors.mean() / iod),
            "inner51_mean_error_mm": float(errors[INNER_51].mean()),
            "inner51_mismatch_pct": float(100 * bad[INNER_51].mean()),
            "jaw_to_contour_mean_mm": float(to_contour.mean()),
            "group_mean_error_mm": {g: round(float(errors[i].mean()), 3) for g, i in LANDMARK_GROUPS.items()},
            "per_landmark_error_mm": [round(float(e), 2) for e in errors]}


#: iBUG-68 indices of the MeshMonk demo face's five points, in its CSV's order (subject's right
#: inner eye corner, left inner eye corner, nose tip, right and left mouth corners).
DEMOFACE_IBUG = (39, 42, 30, 48, 54)


def five_point_errors(found: ArrayLike, truth: ArrayLike) -> dict:
    """Errors of iBUG-68 landmarks `found` (68, 3) mm at :data:`DEMOFACE_IBUG` against the demo
    face's five points `truth` (5, 3) mm: per point, mean, and per group (eyes, nose, mouth)."""
    found = np.asarray(found, dtype=np.float64).reshape(-1, 3)
    truth = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    if found.shape != (68, 3) or truth.shape != (5, 3):
        raise ValueError(f"five-point errors need 68 found and 5 true points, got {len(found)} and {len(truth)}")
    errors = np.linalg.norm(found[list(DEMOFACE_IBUG)] - truth, axis=1)
    return {"mean_error_mm": float(errors.mean()), "max_error_mm": float(errors.max()),
            "group_mean_error_mm": {"eyes": float(errors[:2].mean()), "nose": float(errors[2]),
                                    "mouth": float(errors[3:].mean())},
            "per_point_error_mm": [round(float(e), 2) for e in errors]}


def evaluate_real_case(model_mesh, model_landmarks: Landmarks, input_mesh, truth: Landmarks, *,
                       out_dir: Path | str | None = None, matcher=None) -> dict:
    """Landmark a real scan from a model and compare with the scan's own annotation (both iBUG-68).

    The truth is put on the input surface first (annotations float a little off it). Writes
    ``real_case.json`` and ``real_case_errors.png`` in `out_dir` when given; returns
    :func:`real_case_errors` plus ``seconds`` and the found ``positions_mm`` (68, 3).
    """
    from facereg.io.atomic import atomic_write_text

    if matcher is None:
        from facereg.landmarks.match import match_landmarks, require_plausible

        def matcher(model, model_lm, scan):   # as `facereg landmark`: an implausible face raises (exit 3)
            return require_plausible(match_landmarks(model, model_lm, scan), path=input_mesh.name).landmarks.positions
    on_surface = input_mesh.closest_points(truth.positions).points
    start = time.perf_counter()
    found = matcher(model_mesh, model_landmarks, input_mesh)
    report = {**real_case_errors(found, on_surface), "seconds": time.perf_counter() - start,
              "model": model_mesh.name, "input": input_mesh.name,
              "positions_mm": np.round(np.asarray(found, dtype=np.float64), 3).tolist()}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "real_case.json", json.dumps(report, indent=1) + "\n")
        landmark_error_plot(np.asarray(report["per_landmark_error_mm"]), truth, out / "real_case_errors.png",
                            title=f"real case {model_mesh.name} -> {input_mesh.name}: error (mm)", label="error (mm)")
    return report


def evaluate_landmarks(dataset_dir: Path | str, *, out_dir: Path | str, subjects: int | None = None,
                       matcher=None, progress=None) -> dict:
    """Run protocols II and III and write ``landmarks.md``, ``landmarks.json`` and
    ``landmark_errors_II.png`` / ``_III.png`` in `out_dir`; returns the summary table (also
    ``timing_s``, ``per_landmark_mean_error_mm`` per protocol and the ``reference`` model scan).

    Parameters
    ----------
    dataset_dir : path
        A synthetic scan database (:mod:`facereg.datasets.synth` layout).
    out_dir : path
        Folder for the report files (created).
    subjects : int, optional
        Use only the first n subjects.
    matcher : callable, optional
        ``(model_mesh, model_landmarks, input_mesh) -> (k, 3)``; default the structural matcher.
    """
    from facereg.io.atomic import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = run_protocols(dataset_dir, matcher=matcher, subjects=subjects, progress=progress)
    if not results:
        raise DatasetError("the dataset has no pairs to evaluate (needs neutral + expressions, or "
                           "two subjects)", path=dataset_dir)
    table = summary_table(results)
    seconds = [r.seconds for r in results]
    table["timing_s"] = {"mean": float(np.mean(seconds)), "max": float(np.max(seconds))}
    means = {protocol: per_landmark_mean_errors([r for r in results if r.protocol == protocol])
             for protocol in ("II", "III") if any(r.protocol == protocol for r in results)}
    table["per_landmark_mean_error_mm"] = {
        protocol: [None if not np.isfinite(e) else round(float(e), 2) for e in mean]
        for protocol, mean in means.items()}
    table["reference"] = results[0].model
    table["outcomes"] = breakdown(results)
    atomic_write_text(out / "landmarks.md", markdown_table(table) + "\n")
    atomic_write_text(out / "landmarks.json", json.dumps(table, indent=1) + "\n")
    first = results[0]
    reference = read_landmarks(Path(dataset_dir) / first.model.split("/")[0] / "neutral.landmarks.json", unit="mm")
    for protocol, mean in means.items():
        landmark_error_plot(mean, reference, out / f"landmark_errors_{protocol}.png",
                            title=f"protocol {protocol}: mean error per landmark (mm)")
    return table
