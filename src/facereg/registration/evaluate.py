"""Evaluation of registrations against the synthetic database's ground truth.

Every synthetic scan vertex j knows the point of the ICT-FaceKit model it was sampled from
(``gt.npz``: ICT triangle ``vertex_face[j]``, barycentric ``vertex_barycentric[j]``). A registered
vertex lies on scan triangle t at barycentric b; its facial point in a common reference is

    P = sum_j b_j * R_j,    R_j = sum_k c_jk * reference[ict_faces[vertex_face[j], k]],

with the reference the ICT *generic neutral* mesh: the same facial point has the same reference
coordinates in every person and expression. Correspondence error of vertex i between two
registrations A and B is ``|P_A(i) - P_B(i)|`` in mm, over vertices on the scan in both; pairs are
the same person across expressions (neutral vs each expression) and different people with the same
expression (first subject vs each other one).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from facereg.errors import DatasetError
from facereg.registration.base import load_base
from facereg.registration.dataset import open_registered
from facereg.registration.quality import mesh_quality
from facereg.registration.subdivide import FALLBACK, PROJECTED

#: Zones of :func:`vertex_zones`, in report order.
ZONES = ("centre", "forehead", "cheek_nose", "side", "lips", "eye_right", "eye_left")


def vertex_zones(base, topology) -> NDArray[np.str_]:
    """(n,) zone name per fine vertex, from its frontal design position (see :data:`ZONES`).

    Triangles of the base regions 'lips', 'eye_right', 'eye_left' give their region; the rest of
    the face is split on the schematic layout (mm): 'side' where |x| > 50 (beyond the outer eye
    corners: temples, jaw sides), 'forehead' above y = 48 (the brow line), 'cheek_nose' for
    12 < |x| <= 50 and -25 < y < 15 (cheeks and nose sides), 'centre' elsewhere (nose ridge,
    brows, chin, around the mouth).
    """
    layout = base.schematic_layout()
    xy = np.einsum("nj,njd->nd", topology.vertex_barycentric,
                   layout[base.triangles[topology.vertex_parent_face]])
    region = np.array(base.regions)[topology.vertex_parent_face]
    ax, y = np.abs(xy[:, 0]), xy[:, 1]
    zone = np.full(len(xy), "centre", dtype=object)
    zone[ax > 50] = "side"
    zone[(ax <= 50) & (y > 48)] = "forehead"
    zone[(ax > 12) & (ax <= 50) & (y > -25) & (y < 15)] = "cheek_nose"
    zone[region != "face"] = region[region != "face"]
    return zone.astype(str)


def vertex_levels(topology) -> NDArray[np.int64]:
    """(n,) subdivision level at which each fine vertex appears (0 = base point)."""
    counts = np.asarray(topology.level_vertex_count)
    return np.searchsorted(counts, np.arange(topology.vertex_count), side="right")


def error_table(errors: list[NDArray], labels: list[NDArray]) -> dict:
    """Mean / p95 / share above 10 mm of correspondence errors grouped by a per-vertex label.

    Parameters
    ----------
    errors : list of (k_i,) float
        Errors of one pair each (mm).
    labels : list of (k_i,)
        The label of each error's vertex (zone, region, level, ...).
    """
    if not errors:
        return {}
    flat, keys = np.concatenate(errors), np.concatenate(labels)
    table = {}
    for key in sorted(set(keys.tolist()), key=lambda k: (ZONES.index(k) if k in ZONES else len(ZONES), str(k))):
        e = flat[keys == key]
        table[str(key)] = {"mean_mm": round(float(e.mean()), 3), "p95_mm": round(float(np.percentile(e, 95)), 3),
                           "over_10mm": round(float((e > 10.0).mean()), 4), "count": int(len(e))}
    return table


def reference_points(scan_faces: NDArray, scan_face: NDArray, scan_barycentric: NDArray,
                     vertex_face: NDArray, vertex_barycentric: NDArray, reference_vertices: NDArray,
                     reference_faces: NDArray) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Reference-mesh coordinates of points on a scan.

    Parameters
    ----------
    scan_faces : (m, 3) int
        The scan's triangles.
    scan_face, scan_barycentric : (k,) int, (k, 3) float
        The points, as scan triangle + barycentric coordinates.
    vertex_face, vertex_barycentric : (n,) int, (n, 3) float
        Ground truth per scan vertex: reference triangle and barycentric (-1: no ground truth).
    reference_vertices, reference_faces : (r, 3) float, (f, 3) int
        The common reference mesh (ICT generic neutral), mm.

    Returns
    -------
    points : (k, 3) float
        Reference coordinates (mm); NaN where invalid.
    valid : (k,) bool
        All three scan corners have ground truth.
    """
    vertex_face = np.asarray(vertex_face, dtype=np.int64)
    has_truth = vertex_face >= 0
    per_vertex = np.einsum("nj,njd->nd", vertex_barycentric,
                           reference_vertices[reference_faces[np.maximum(vertex_face, 0)]])
    corners = scan_faces[scan_face]                       # (k, 3) scan vertex indices
    valid = has_truth[corners].all(axis=1) & (scan_face >= 0)
    points = np.einsum("kj,kjd->kd", scan_barycentric, per_vertex[corners])
    points[~valid] = np.nan
    return points, valid


def _load_reference(reference):
    if reference is not None:
        return np.asarray(reference[0], dtype=np.float64), np.asarray(reference[1], dtype=np.int64)
    from facereg.models.ict import load_ict

    model = load_ict()
    return model.neutral, model.faces


def _summary(errors: list[NDArray]) -> dict:
    if not errors:
        return {"pairs": 0}
    flat = np.concatenate(errors)
    return {"pairs": len(errors), "mean_mm": float(flat.mean()), "median_mm": float(np.median(flat)),
            "p95_mm": float(np.percentile(flat, 95)), "max_mm": float(flat.max()),
            "pair_means_mm": [float(e.mean()) for e in errors]}


def evaluate_registration(dataset_dir: Path | str, registered_dir: Path | str, *,
                          reference: tuple[NDArray, NDArray] | None = None) -> dict:
    """Correspondence error, surface distance, coverage and fold-overs of a registered dataset.

    Parameters
    ----------
    dataset_dir : path
        The scan folder with ground truth (``<subject>/<expr>.obj`` + ``<expr>.gt.npz``).
    registered_dir : path
        Its registered dataset (:func:`~facereg.registration.dataset.register_dataset`).
    reference : (vertices, faces), optional
        Reference mesh the ground truth indexes; default the ICT generic neutral mesh.

    Returns
    -------
    dict with ``same_person`` and ``across_people`` correspondence summaries (mm; mean, median,
    p95, max over all vertex pairs; each with ``by_zone``, ``by_region`` and ``by_level`` tables of
    mean / p95 / share above 10 mm, see :func:`vertex_zones`), ``by_region`` (mean per base region
    over all pairs),
    ``surface_distance_mm`` (mean/max over on-scan vertices), ``coverage`` (fraction on the scan),
    ``fold_overs`` (per scan and total), ``mesh_quality`` (per scan: fold-overs, local flips, smallest
    angle, sliver share, normal jumps, degenerate triangles, see
    :func:`~facereg.registration.quality.mesh_quality`; and a ``summary``), ``scans``.
    """
    from facereg.io import load_mesh

    dataset_dir = Path(dataset_dir)
    registered = open_registered(registered_dir)
    reference_vertices, reference_faces = _load_reference(reference)
    topology = registered.topology
    try:
        base = load_base(registered.manifest["base"])
        regions = np.array(base.regions)[topology.vertex_parent_face]
        zones = vertex_zones(base, topology)
    except Exception:   # a custom base not shipped: no region breakdown
        regions = np.array(["face"] * topology.vertex_count)
        zones = regions
    levels = vertex_levels(topology)
    points, distances, coverage, folds, quality = {}, [], [], {}, {}
    for subject, expression in registered.scans:
        gt_path = dataset_dir / subject / f"{expression}.gt.npz"
        if not gt_path.is_file():
            raise DatasetError(f"no ground truth {subject}/{expression}.gt.npz", path=dataset_dir)
        with np.load(gt_path) as gt:
            vertex_face, vertex_bary = gt["vertex_face"], gt["vertex_barycentric"]
        scan = load_mesh(dataset_dir / subject / f"{expression}.obj", unit="mm", load_texture=False)
        side = registered.sidecar(subject, expression)
        on_scan = (side["status"] & (PROJECTED | FALLBACK)) > 0
        p, valid = reference_points(scan.faces, side["scan_face"], side["scan_barycentric"], vertex_face,
                                    vertex_bary, reference_vertices, reference_faces)
        points[subject, expression] = (p, valid & on_scan)
        vertices = registered.vertices(subject, expression)
        distances.append(scan.closest_points(vertices[on_scan]).distance_mm)
        coverage.append(float(on_scan.mean()))
        folds[f"{subject}/{expression}"] = int(side["fold_mask"].sum())
        quality[f"{subject}/{expression}"] = mesh_quality(vertices, topology.faces, fold_mask=side["fold_mask"])

    same, across, region_errors = [], [], {r: [] for r in np.unique(regions)}
    where = {"same": [], "across": []}

    def add(errors_list, a, b):
        both = a[1] & b[1]
        if not both.any():
            return
        error = np.linalg.norm(a[0][both] - b[0][both], axis=1)
        errors_list.append(error)
        where["same" if errors_list is same else "across"].append(np.flatnonzero(both))
        for region in region_errors:
            mask = regions[both] == region
            if mask.any():
                region_errors[region].append(error[mask])

    subjects = sorted({s for s, _ in points})
    for subject in subjects:
        if (subject, "neutral") in points:
            for (s, e) in points:
                if s == subject and e != "neutral":
                    add(same, points[subject, "neutral"], points[s, e])
    expressions = sorted({e for _, e in points})
    for expression in expressions:
        have = [s for s in subjects if (s, expression) in points]
        for other in have[1:]:
            add(across, points[have[0], expression], points[other, expression])
    all_distance = np.concatenate(distances) if distances else np.array([0.0])
    summaries = {}
    for key, errors in (("same", same), ("across", across)):
        summary = _summary(errors)
        for name, label in (("by_zone", zones), ("by_region", regions), ("by_level", levels)):
            summary[name] = error_table(errors, [label[i] for i in where[key]])
        summaries[key] = summary
    return {"scans": len(points), "vertex_count": topology.vertex_count,
            "base": registered.manifest["base"], "levels": registered.manifest["levels"],
            "landmarks": registered.manifest.get("landmarks"),
            "same_person": summaries["same"], "across_people": summaries["across"],
            "by_region": {r: float(np.concatenate(e).mean()) for r, e in region_errors.items() if e},
            "surface_distance_mm": {"mean": float(all_distance.mean()), "max": float(all_distance.max())},
            "coverage": {"mean": float(np.mean(coverage)), "min": float(np.min(coverage))},
            "fold_overs": {"total": int(sum(folds.values())), "per_scan": folds},
            "mesh_quality": {"per_scan": quality, "summary": _quality_summary(quality)}}


def _quality_summary(quality: dict) -> dict:
    """Worst and mean of the per-scan mesh-quality figures (:func:`~facereg.registration.quality.mesh_quality`)."""
    if not quality:
        return {}
    rows = list(quality.values())

    def column(key):
        return np.array([row[key] for row in rows], dtype=np.float64)

    folds, flips, jumps = column("fold_overs"), column("local_flips"), column("normal_jumps")
    return {"fold_overs_max": int(folds.max()), "fold_overs_mean": round(float(folds.mean()), 2),
            "scans_over_5_fold_overs": int((folds > 5).sum()), "local_flips_max": int(flips.max()),
            "min_angle_deg": float(column("min_angle_deg").min()),
            "sliver_share_mean": round(float(column("sliver_share").mean()), 5),
            "normal_jumps_max": int(jumps.max()), "normal_jumps_mean": round(float(jumps.mean()), 1),
            "degenerate_total": int(column("degenerate").sum())}


def format_registration_report(report: dict) -> str:
    """A Markdown summary of :func:`evaluate_registration`'s report: totals, then per zone."""
    lines = [f"Registration of {report['scans']} scans ({report['base']}, {report['levels']} levels, "
             f"{report['vertex_count']} vertices), landmarks: {report.get('landmarks', '?')}", "",
             "| correspondence | pairs | mean mm | median mm | p95 mm |", "|---|---:|---:|---:|---:|"]
    for kind in ("same_person", "across_people"):
        row = report[kind]
        lines.append(f"| {kind.replace('_', ' ')} | {row['pairs']} | {row['mean_mm']:.2f} | {row['median_mm']:.2f} "
                     f"| {row['p95_mm']:.2f} |")
    lines += ["", "| zone | same person mean / p95 mm | across people mean / p95 mm |", "|---|---:|---:|"]
    zones = list(report["same_person"].get("by_zone", {}))
    for zone in zones:
        same = report["same_person"]["by_zone"][zone]
        across = report["across_people"].get("by_zone", {}).get(zone)
        across_text = f"{across['mean_mm']:.2f} / {across['p95_mm']:.2f}" if across else "-"
        lines.append(f"| {zone} | {same['mean_mm']:.2f} / {same['p95_mm']:.2f} | {across_text} |")
    coverage, folds = report["coverage"], report["fold_overs"]
    lines += ["", f"surface distance {report['surface_distance_mm']['mean']:.3g} mm mean; coverage "
              f"{coverage['mean']:.1%} mean ({coverage['min']:.1%} min); fold-overs {folds['total']} in all"]
    quality = report.get("mesh_quality", {})
    if quality.get("per_scan"):
        summary = quality["summary"]
        lines += ["", f"mesh quality: fold-overs per scan {summary['fold_overs_mean']:.1f} mean, "
                  f"{summary['fold_overs_max']} max ({summary['scans_over_5_fold_overs']} scans above 5); local flips "
                  f"{summary['local_flips_max']} max; smallest angle {summary['min_angle_deg']:.2f} deg; "
                  f"normal jumps (> 60 deg) {summary['normal_jumps_mean']:.0f} mean, {summary['normal_jumps_max']} max; "
                  f"degenerate triangles {summary['degenerate_total']}", "",
                  "| scan | fold-overs | local flips | min angle deg | slivers < 10 deg | normal jumps |",
                  "|---|---:|---:|---:|---:|---:|"]
        worst = sorted(quality["per_scan"].items(), key=lambda item: -item[1]["fold_overs"])
        for name, row in worst:
            lines.append(f"| {name} | {row['fold_overs']} | {row['local_flips']} | {row['min_angle_deg']:.2f} "
                         f"| {row['sliver_share']:.2%} | {row['normal_jumps']} |")
    return "\n".join(lines)
