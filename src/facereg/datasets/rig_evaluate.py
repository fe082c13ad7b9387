"""How well ``facereg rig`` reproduces known expression shapes: synthetic people scanned shape by shape.

For each synthetic person (ICT identity weights drawn as in :mod:`facereg.datasets.synth`, a
procedural albedo, one head pose for all of the person's scans) the virtual scanner
(:func:`facereg.datasets.scanner.scan_instance`) scans the neutral and every ARKit shape at weight 1
(ICT's split ``browInnerUp`` / ``cheekPuff`` halves both at 1), and each scan is registered with its
ground-truth landmarks, as ``facereg register-dataset --landmarks truth`` does. The rig is built on
the registered neutral W0 alone; for shape k the truth is the registered shape scan Wk, and

* ``transfer_mm``: mean over the shape's region of ``|W0 + D_k - Wk|`` (D_k the rig's shape),
* ``no_motion_mm``: the same for ``D_k = 0`` (``|W0 - Wk|``), the error of doing nothing,
* ``ratio``: transfer over no motion (the target is <= 0.5 for every shape),
* ``lid_gap_mm`` (per person): upper-to-lower lid distance at rest, on the rig at eyeBlink = 1 and
  on the registered blink scan,
* ``exact_mm``: mean ``|D_k - T_k|`` against the exact motion T_k of the same surface points
  (ICT's delta at each registered vertex's ICT correspondence, no registration noise), with
  ``exact_no_motion_mm`` (mean ``|T_k|``) and their ratio. The registered truth Wk - W0 also
  contains the registration's own sliding: subdivision vertices between base points that an
  expression moves land on other surface points than in the neutral, which no transfer of surface
  motion reproduces (the plain peer shows the same floor).
* ``sliding_mm``: mean ``|(Wk - W0) - T_k|``, how far the registered truth itself is from the exact
  motion (chiefly tangential: skin sliding between landmarks that the shape scan's registration does
  not follow, e.g. the cheek rising in a squint), and ``sliding_ratio`` = sliding over no motion: the
  ratio the exact motion itself scores against the registered truth. Where it exceeds 0.5 the
  registered-truth target is out of reach of any transfer of the true surface motion.
* ``surface_mm`` / ``surface_no_motion_mm``: mean distance from the region's vertices of the rig's
  shape (``W0 + D_k``) / of the neutral to the shape's scan surface, and their ``surface_ratio``:
  the shape's geometry without its parametrisation (blind to sliding along the surface).

A shape's region is where its exact motion exceeds ``max(0.3 mm, 10 % of its largest)`` and both
registrations are on the scan (vertices off the scan carry no measurement). The same measures are
given for two peers on the same scans: ``plain`` (ICT's displacements rotated into the person's
frame) and ``scaled`` (also scaled by the face-size ratio), the other methods of
:mod:`facereg.animation.transfer`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from facereg.animation.arkit import ARKIT_FROM_ICT, ARKIT_NAMES
from facereg.animation.rig import build_rig, ict_shapes, lid_gaps
from facereg.animation.transfer import face_size_ratio, neutral_similarity
from facereg.io.landmarks import Landmarks
from facereg.registration import OUTSIDE, register

PEERS = ("plain", "scaled")


@dataclass
class RigEvaluation:
    """Per-person, per-shape errors (mm) of the rig and its peers."""

    people: list[dict] = field(default_factory=list)   # {person, seconds_rig, shapes: {name: {...}}}
    names: list[str] = field(default_factory=list)

    def per_shape(self) -> dict[str, dict[str, float]]:
        """Mean over people of every measure, per shape."""
        out = {}
        for name in self.names:
            rows = [p["shapes"][name] for p in self.people if name in p["shapes"]]
            out[name] = {key: float(np.mean([r[key] for r in rows])) for key in rows[0]} if rows else {}
        return out

    def summary(self) -> dict:
        table = self.per_shape()
        transfer = np.array([table[n]["transfer_mm"] for n in self.names])
        ratio = np.array([table[n]["ratio"] for n in self.names])
        out = {"shapes": len(self.names), "people": len(self.people),
               "mean_transfer_mm": float(transfer.mean()), "mean_no_motion_mm":
               float(np.mean([table[n]["no_motion_mm"] for n in self.names])),
               "mean_exact_mm": float(np.mean([table[n]["exact_mm"] for n in self.names])),
               "max_ratio": float(ratio.max()), "worst_shape": self.names[int(ratio.argmax())],
               "max_exact_ratio": float(max(table[n]["exact_ratio"] for n in self.names)),
               "worst_exact_shape": max(self.names, key=lambda n: table[n]["exact_ratio"]),
               "shapes_over_half": [n for n, r in zip(self.names, ratio) if r > 0.5],
               "shapes_whose_exact_motion_is_over_half": [n for n in self.names if table[n]["sliding_ratio"] > 0.5],
               "max_surface_ratio": float(max(table[n]["surface_ratio"] for n in self.names)),
               "worst_surface_shape": max(self.names, key=lambda n: table[n]["surface_ratio"]),
               "mean_surface_mm": float(np.mean([table[n]["surface_mm"] for n in self.names])),
               "rig_seconds": [p["seconds_rig"] for p in self.people],
               "rig_cpu_seconds": [p["cpu_seconds_rig"] for p in self.people]}
        for peer in PEERS:
            out[f"mean_{peer}_mm"] = float(np.mean([table[n][f"{peer}_mm"] for n in self.names]))
        out["targets"] = {"every_ratio_le_0.5": bool(ratio.max() <= 0.5), "mean_le_1mm": bool(transfer.mean() <= 1.0),
                          "exact_every_ratio_le_0.5": bool(out["max_exact_ratio"] <= 0.5),
                          "exact_mean_le_1mm": bool(out["mean_exact_mm"] <= 1.0),
                          "surface_every_ratio_le_0.5": bool(out["max_surface_ratio"] <= 0.5)}
        return out

    def markdown(self) -> str:
        table = self.per_shape()
        lines = ["| shape | rig (mm) | no motion (mm) | ratio | plain (mm) | scaled (mm) | exact: rig (mm) | "
                 "exact: no motion (mm) | exact ratio | truth's sliding (mm) | exact motion's ratio | "
                 "surface: rig (mm) | surface: no motion (mm) | surface ratio |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name in self.names:
            r = table[name]
            lines.append(f"| {name} | {r['transfer_mm']:.2f} | {r['no_motion_mm']:.2f} | {r['ratio']:.2f} | "
                         f"{r['plain_mm']:.2f} | {r['scaled_mm']:.2f} | {r['exact_mm']:.2f} | "
                         f"{r['exact_no_motion_mm']:.2f} | {r['exact_ratio']:.2f} | {r['sliding_mm']:.2f} | "
                         f"{r['sliding_ratio']:.2f} | {r['surface_mm']:.2f} | {r['surface_no_motion_mm']:.2f} | "
                         f"{r['surface_ratio']:.2f} |")
        s = self.summary()
        exact_still = np.mean([table[n]["exact_no_motion_mm"] for n in self.names])
        lines.append(f"| **mean** | **{s['mean_transfer_mm']:.2f}** | {s['mean_no_motion_mm']:.2f} | "
                     f"max {s['max_ratio']:.2f} | {s['mean_plain_mm']:.2f} | {s['mean_scaled_mm']:.2f} | "
                     f"**{s['mean_exact_mm']:.2f}** | {exact_still:.2f} | max {s['max_exact_ratio']:.2f} | "
                     f"{np.mean([table[n]['sliding_mm'] for n in self.names]):.2f} | "
                     f"max {max(table[n]['sliding_ratio'] for n in self.names):.2f} | {s['mean_surface_mm']:.2f} | "
                     f"{np.mean([table[n]['surface_no_motion_mm'] for n in self.names]):.2f} | "
                     f"max {s['max_surface_ratio']:.2f} |")
        return "\n".join(lines)


def _registered_points(registration, scan, model, deltas: NDArray) -> NDArray[np.float64]:
    """(k, n, 3) the ICT deltas (k, 26719, 3) at each registered vertex's ICT surface point (via the scan)."""
    scan_corners = scan.mesh.faces[registration.scan_face]                          # (n, 3) scan vertices
    tri = model.faces[scan.vertex_face[scan_corners]]                              # (n, 3 scan v, 3 ict v)
    weights = registration.scan_barycentric[:, :, None] * scan.vertex_barycentric[scan_corners]   # (n, 3, 3)
    return np.einsum("nab,knabd->knd", weights, deltas[:, tri])


def evaluate_rig(*, people: int = 2, seed: int = 0, names: list[str] | None = None, levels: int = 4,
                 noise_mm: float = 0.1, width: int = 300, height: int = 360, progress=None) -> RigEvaluation:
    """Scan, register and rig synthetic people; compare every shape with its registered scan.

    Parameters
    ----------
    people : int
        Synthetic people (identity seeds ``(seed, person)``, as :mod:`facereg.datasets.synth`).
    seed : int
    names : list of str, optional
        ARKit shapes to measure (default the 51 ICT has).
    levels : int
        Registration levels (ibug68 base).
    noise_mm : float
        Scanner depth noise; no holes (a hole would only remove vertices from the comparison).
    width, height : int
        Range image size.
    progress : callable, optional
        ``progress(done, total)`` after every scan.
    """
    from facereg.datasets.albedo import face_landmark_uv, paint_albedo
    from facereg.datasets.scanner import part_codes, scan_instance
    from facereg.datasets.synth import SynthParams, identity_weights, random_pose
    from facereg.models.ict import load_ict

    model = load_ict()
    names = [n for n in (names or ARKIT_NAMES) if ARKIT_FROM_ICT.get(n)]
    params = SynthParams(seed=seed, width=width, height=height, noise_mm=noise_mm, holes=0.0, texture_scale=1)
    camera = params.camera
    codes = part_codes(model)
    landmark_uv = face_landmark_uv(model)
    pivot = model.neutral[model.landmark_vertices()].mean(axis=0)
    shapes = ict_shapes(base="ibug68", levels=levels)
    result = RigEvaluation(names=list(names))
    total, done = people * (len(names) + 1), 0
    for person in range(people):
        rng = np.random.default_rng([seed, person, 777])
        id_weights = identity_weights(params, person, model.identity_count)
        albedo = paint_albedo(model, rng=np.random.default_rng([seed, person, 1000]), size=256,
                              landmark_uv=landmark_uv)
        pose, _ = random_pose(params, pivot, rng)

        def scan_and_register(expression_weights, index):
            instance = model.instance(id_weights, expression_weights)
            posed = instance @ pose[:3, :3].T + pose[:3, 3]
            scan = scan_instance(model, posed, albedo, camera, rng=np.random.default_rng([seed, person, index]),
                                 noise_mm=noise_mm, holes=0.0, texture_scale=1, codes=codes)
            landmarks = Landmarks.from_scheme("ibug68", scan.landmark_positions)
            return scan, register(scan.mesh, landmarks, base="ibug68", levels=levels)

        scan0, reg0 = scan_and_register(None, 0)
        done += 1
        if progress:
            progress(done, total)
        started, cpu = time.perf_counter(), time.process_time()
        rig = build_rig(reg0.vertices, reg0.faces, names="arkit", status=reg0.status, shapes=shapes,
                        base_name="ibug68", levels=levels)
        seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - cpu
        # peers on the same frame fit as the rig's
        weights = np.where((reg0.status & OUTSIDE) > 0, 0.0, 1.0)
        fit = neutral_similarity(shapes.neutral, reg0.vertices, mask=weights)
        size_ratio = face_size_ratio(shapes.neutral, reg0.vertices, mask=weights)
        record = {"person": person, "seconds_rig": seconds, "cpu_seconds_rig": cpu_seconds, "shapes": {}}
        for k, name in enumerate(names, start=1):
            ict_weights = {part: 1.0 for part in ARKIT_FROM_ICT[name]}
            scan_k, reg_k = scan_and_register(ict_weights, k)
            rows = [model.expression_index(p) for p in ARKIT_FROM_ICT[name]]
            delta = np.asarray(model.expression_deltas[rows], dtype=np.float64).sum(axis=0)[None]
            exact = _registered_points(reg0, scan0, model, delta)[0] @ pose[:3, :3].T   # scan frame
            magnitude = np.linalg.norm(exact, axis=1)
            reliable = ((reg0.status & OUTSIDE) == 0) & ((reg_k.status & OUTSIDE) == 0)
            region = reliable & (magnitude > max(0.3, 0.1 * magnitude[reliable].max(initial=0.0)))
            truth = reg_k.vertices - reg0.vertices
            source = np.tensordot(np.ones(len(rows)), shapes.displacements[[shapes.names.index(p)
                                                                            for p in ARKIT_FROM_ICT[name]]],
                                  axes=1).astype(np.float64)
            plain = source @ fit.rotation.T
            candidates = {"transfer": rig.displacement(name), "no_motion": np.zeros_like(truth),
                          "plain": plain, "scaled": plain * size_ratio}
            row = {f"{key}_mm": float(np.linalg.norm(d - truth, axis=1)[region].mean()) if region.any() else 0.0
                   for key, d in candidates.items()}
            row["ratio"] = row["transfer_mm"] / max(row["no_motion_mm"], 1e-9)
            row["exact_mm"] = float(np.linalg.norm(rig.displacement(name) - exact, axis=1)[region].mean()) \
                if region.any() else 0.0
            row["exact_no_motion_mm"] = float(magnitude[region].mean()) if region.any() else 0.0
            row["exact_ratio"] = row["exact_mm"] / max(row["exact_no_motion_mm"], 1e-9)
            row["sliding_mm"] = float(np.linalg.norm(truth - exact, axis=1)[region].mean()) if region.any() else 0.0
            row["sliding_ratio"] = row["sliding_mm"] / max(row["no_motion_mm"], 1e-9)
            if region.any():
                surface = scan_k.mesh.closest_points(np.concatenate([(reg0.vertices + rig.displacement(name))[region],
                                                                     reg0.vertices[region]])).distance_mm
                row["surface_mm"] = float(surface[:region.sum()].mean())
                row["surface_no_motion_mm"] = float(surface[region.sum():].mean())
            else:
                row["surface_mm"] = row["surface_no_motion_mm"] = 0.0
            row["surface_ratio"] = row["surface_mm"] / max(row["surface_no_motion_mm"], 1e-9)
            row["region_vertices"] = int(region.sum())
            record["shapes"][name] = row
            if name in ("eyeBlinkLeft", "eyeBlinkRight"):
                side = "left" if name == "eyeBlinkLeft" else "right"
                record.setdefault("lid_gap_mm", {})[side] = {
                    "rest": lid_gaps(reg0.vertices, "ibug68")[side],
                    "rig_blink": lid_gaps(reg0.vertices + rig.displacement(name), "ibug68")[side],
                    "scan_blink": lid_gaps(reg_k.vertices, "ibug68")[side]}
            done += 1
            if progress:
                progress(done, total)
        result.people.append(record)
    return result


__all__ = ["PEERS", "RigEvaluation", "evaluate_rig"]
