"""A human-readable summary of a .fap stream (what `facereg mpeg4 info` prints)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facereg.io.fap import read_fap
from facereg.mpeg4.tables import FAPS


def describe_fap_file(path: Path | str) -> str:
    """Header, frame count and duration, and per FAP sent: unit, frames sent, value range."""
    stream = read_fap(path)
    numbers = (f", frame numbers {stream.frame_numbers[0]}..{stream.frame_numbers[-1]}"
               if stream.frame_count else "")
    lines = [f"{path}: version {stream.version}, name {stream.name!r}, {stream.frame_rate:g} fps, "
             f"{stream.frame_count} frames ({stream.duration_s:.2f} s){numbers}"]
    for column in np.flatnonzero(stream.mask.any(axis=0)):
        fap = FAPS[column + 1]
        sent = stream.values[stream.mask[:, column], column]
        lines.append(f"  {fap.number:2d} {fap.name:<22} {fap.fapu or '-':<5} "
                     f"{int(stream.mask[:, column].sum()):4d} frames  {sent.min():9.0f} .. {sent.max():9.0f}")
    return "\n".join(lines)
