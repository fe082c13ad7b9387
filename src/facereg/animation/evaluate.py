"""Evaluation of expression transfer against real registered expressions (issue 6).

For pairs of people A -> B of a registered dataset, every expression A has is transferred onto B's
neutral and compared with B's own registered expression of the same name (aligned to B's neutral
the same way): per-vertex error in mm, its mean and 95th percentile, for plain, scaled and
deformation transfer, and for the baseline of no motion (B's neutral itself). With the synthetic
database, B's registered expression is the truth the scans were made from.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from facereg.animation.person import NEUTRAL, dataset_status, person_from_dataset, person_motion
from facereg.animation.reliability import HarmonicFill, fill_unreliable
from facereg.animation.transfer import METHODS, DeformationTransfer, frame_mask, transfer_displacements
from facereg.errors import DatasetError

BASELINE = "no motion"


class TransferRecord(NamedTuple):
    source: str
    target: str
    expression: str
    method: str            # "no motion", "plain", "scaled" or "deformation"
    mean_mm: float         # mean vertex error
    p95_mm: float          # 95th-percentile vertex error
    vertex_count: int = 0  # vertices compared (those where B's expression is measured, not OUTSIDE)


class TransferEvaluation(NamedTuple):
    """All records, and Markdown summaries."""

    records: list[TransferRecord]
    pairs: list[tuple[str, str]]

    def summary(self) -> dict[str, tuple[float, float]]:
        """Method -> (mean of mean errors, mean of p95 errors) over pairs and expressions, mm."""
        out = {}
        for method in (BASELINE, *METHODS):
            rows = [r for r in self.records if r.method == method]
            if rows:
                out[method] = (float(np.mean([r.mean_mm for r in rows])), float(np.mean([r.p95_mm for r in rows])))
        return out

    def markdown(self) -> str:
        """Two Markdown tables: by method, and by expression x method (mean / p95 mm)."""
        lines = [f"Expression transfer, {len(self.pairs)} pairs (A -> B), error against B's registered "
                 "expression, mm", "", "| method | mean error | 95th percentile |", "|---|---:|---:|"]
        for method, (mean, p95) in self.summary().items():
            lines.append(f"| {method} | {mean:.3f} | {p95:.3f} |")
        expressions = list(dict.fromkeys(r.expression for r in self.records))
        methods = [m for m in (BASELINE, *METHODS) if any(r.method == m for r in self.records)]
        lines += ["", "| expression | " + " | ".join(f"{m} mean / p95" for m in methods) + " |",
                  "|---|" + "---:|" * len(methods)]
        for expression in expressions:
            cells = []
            for method in methods:
                rows = [r for r in self.records if r.expression == expression and r.method == method]
                cells.append(f"{np.mean([r.mean_mm for r in rows]):.3f} / {np.mean([r.p95_mm for r in rows]):.3f}")
            lines.append(f"| {expression} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def _pairs(subjects: list[str], max_pairs: int) -> list[tuple[str, str]]:
    ring = [(subjects[i], subjects[(i + 1) % len(subjects)]) for i in range(len(subjects))]
    rest = [p for p in itertools.permutations(subjects, 2) if p not in ring]
    return (ring + rest)[:max(1, max_pairs)]


def evaluate_transfer(registered_dir, *, pairs: list[tuple[str, str]] | None = None,
                      max_pairs: int = 6, methods: tuple[str, ...] = METHODS, fill: bool = True,
                      smooth: bool = True) -> TransferEvaluation:
    """Transfer every expression from person A to person B and compare with B's real one.

    A's displacements are taken as :func:`~facereg.animation.person.person_motion` does (aligned,
    vertices off the scan weighted 0 and, with `fill`, filled from reliable neighbours). B's
    registered expression, aligned to B's neutral the same way, is the truth; the error is
    measured on the vertices where it is a measurement (on the scan in B's neutral and
    expression; ``vertex_count`` of each record), since elsewhere it is not a face either.

    Parameters
    ----------
    registered_dir : path or RegisteredDataset
        Registered-dataset folder with at least two people having a neutral and common expressions.
    pairs : list of (source, target), optional
        Default: the ring s0 -> s1 -> ... -> s0, then the other ordered pairs, up to `max_pairs`.
    methods : tuple of str
        Transfer methods to evaluate (subset of "plain", "scaled", "deformation").
    fill : bool
        Fill A's unreliable displacements (False measures what the fill gains).
    smooth : bool
        Smooth the transferred displacements crease-aware (:func:`transfer_displacements`; False
        measures what the smoothing gains).

    Returns
    -------
    TransferEvaluation
        Records per (pair, expression, method); ``.markdown()`` for the report table.
    """
    from facereg.registration.dataset import RegisteredDataset, open_registered

    dataset = registered_dir if isinstance(registered_dir, RegisteredDataset) else open_registered(registered_dir)
    people = [s for s in dataset.subjects if dataset.has(s, NEUTRAL)]
    if len(people) < 2:
        raise DatasetError(f"transfer evaluation needs 2 people with a registered neutral, found {len(people)}",
                           path=dataset.root)
    pairs = _pairs(people, max_pairs) if pairs is None else [tuple(p) for p in pairs]
    faces = dataset.faces
    filler = HarmonicFill(faces, int(faces.max()) + 1)
    cache: dict[str, tuple] = {}

    def person(name: str):   # motion (A side), measured motion (B side), neutral status; once per person
        if name not in cache:
            expressions = person_from_dataset(dataset, name)
            measured = person_motion(expressions, fill=False)
            used = measured
            if fill and measured.reliable is not None:
                used = measured._replace(displacements=fill_unreliable(measured.displacements, faces,
                                                                       measured.reliable, filler=filler))
            cache[name] = (used, measured, dataset_status(dataset, name, NEUTRAL))
        return cache[name]

    solvers: dict[str, DeformationTransfer] = {}
    records: list[TransferRecord] = []
    for source, target in pairs:
        motion, _, _ = person(source)
        _, truth_motion, target_status = person(target)
        common = [e for e in motion.names if e in truth_motion.names]
        if not common:
            continue
        rows = [motion.names.index(e) for e in common]
        truth_rows = [truth_motion.names.index(e) for e in common]
        displacements = motion.displacements[rows]
        target_neutral = truth_motion.neutral
        truth = target_neutral[None] + truth_motion.displacements[truth_rows]
        measured = np.ones(truth.shape[:2], dtype=bool) if truth_motion.reliable is None else \
            truth_motion.reliable[truth_rows]
        mask = frame_mask(motion, target_status)
        results = {BASELINE: np.zeros_like(displacements)}
        for method in methods:
            solver = None
            if method == "deformation":
                solver = solvers.get(target) or solvers.setdefault(target, DeformationTransfer(target_neutral, faces))
            results[method] = transfer_displacements(motion.neutral, displacements, target_neutral, method=method,
                                                     faces=faces, mask=mask, solver=solver, smooth=smooth)
        for method, moved in results.items():
            error = np.linalg.norm(target_neutral[None] + moved - truth, axis=2)    # (k, n)
            for expression, row, keep in zip(common, error, measured):
                values = row[keep] if keep.any() else row
                records.append(TransferRecord(source, target, expression, method, float(values.mean()),
                                              float(np.percentile(values, 95)), int(keep.sum())))
    if not records:
        raise DatasetError("no pair of people shares a registered expression besides neutral", path=dataset.root)
    return TransferEvaluation(records, list(pairs))
