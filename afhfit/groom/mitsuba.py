"""Mitsuba 3 ``linearcurve`` text files: one control point per line, ``x y z radius``.

A blank (or whitespace-only) line ends a strand, as in Mitsuba's own loader. The file holds
radii; the Groom holds diameters.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from afhfit.errors import InputError
from afhfit.groom.common import groom_from_counts, validate_groom, write_atomically
from afhfit.groom.strands import Groom

_LINE = "%.9g %.9g %.9g %.9g\n"  # 9 significant digits: float32 values read back exactly
_STRANDS_PER_CHUNK = 4096  # bounds the memory of the formatting step on large grooms


def read_mitsuba_curves(path: str | os.PathLike) -> Groom:
    """Read a Mitsuba ``linearcurve`` text file into a validated Groom."""
    where = str(path)
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise InputError(f"{where}: not a text file of numbers ({e.reason} at byte {e.start})") from None
    blank = np.array([not line.strip() for line in lines], dtype=bool)
    data_line_numbers = np.flatnonzero(~blank)
    if data_line_numbers.size == 0:
        raise InputError(f"{where}: empty groom (no control points)")
    values = _parse_control_points([lines[i] for i in data_line_numbers], data_line_numbers, where)
    counts = _points_per_strand(blank, data_line_numbers)
    return validate_groom(groom_from_counts(values[:, :3], 2.0 * values[:, 3], counts), where)


def _parse_control_points(data_lines: list[str], line_numbers: np.ndarray, where: str) -> np.ndarray:
    """The (P, 4) numbers of the non-blank lines; a malformed line raises InputError with its number."""
    try:
        values = np.loadtxt(data_lines, dtype=np.float32, ndmin=2, comments=None)
    except ValueError:
        raise InputError(f"{where}: {_first_bad_line(data_lines, line_numbers)}") from None
    if values.shape[1] != 4:
        raise InputError(f"{where}: {_first_bad_line(data_lines, line_numbers)}")
    return values


def _first_bad_line(data_lines: list[str], line_numbers: np.ndarray) -> str:
    """Describe the first line that is not four numbers (run only once parsing has failed)."""
    for text, number in zip(data_lines, line_numbers):
        fields = text.split()
        try:
            [float(v) for v in fields]
        except ValueError:
            fields = None
        if fields is None or len(fields) != 4:
            return f"line {number + 1}: expected 'x y z radius', got {text.strip()[:60]!r}"
    return "could not parse the control points"


def _points_per_strand(blank: np.ndarray, data_line_numbers: np.ndarray) -> np.ndarray:
    """Control points in each strand: a strand starts at a data line that follows a blank line."""
    follows_blank = np.ones(len(blank), dtype=bool)
    follows_blank[1:] = blank[:-1]
    starts = np.flatnonzero(follows_blank[data_line_numbers])  # indices into the data lines
    return np.diff(np.append(starts, len(data_line_numbers)))


def write_mitsuba_curves(groom: Groom, path: str | os.PathLike) -> None:
    """Write ``groom`` as a Mitsuba ``linearcurve`` text file (radius = diameter / 2)."""
    validate_groom(groom, str(path))
    with write_atomically(path) as tmp, open(tmp, "w", encoding="ascii") as f:
        for first in range(0, groom.n_strands, _STRANDS_PER_CHUNK):
            last = min(first + _STRANDS_PER_CHUNK, groom.n_strands)
            if first:
                f.write("\n")
            f.write(_format_strands(groom, first, last))


def _format_strands(groom: Groom, first: int, last: int) -> str:
    """The text of strands ``first`` to ``last - 1``: their lines, a blank line between strands."""
    begin, end = groom.offsets[first], groom.offsets[last]
    rows = np.empty((end - begin, 4), dtype=np.float64)
    rows[:, :3] = groom.points[begin:end]
    rows[:, 3] = groom.diameters[begin:end] / np.float32(2.0)  # halved in float32: exact
    ends_strand = np.zeros(end - begin, dtype=bool)
    ends_strand[groom.offsets[first + 1 : last] - 1 - begin] = True
    template = "".join(np.where(ends_strand, _LINE + "\n", _LINE).tolist())
    return template % tuple(rows.ravel().tolist())
