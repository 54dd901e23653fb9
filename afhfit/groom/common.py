"""What every groom reader and writer shares: building a Groom, checking it, writing files safely."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from afhfit.errors import InputError
from afhfit.groom.strands import Groom


def groom_from_counts(points, diameters, counts) -> Groom:
    """A Groom from per-point positions and diameters and the number of points of each strand."""
    counts = np.asarray(counts, dtype=np.int64)
    offsets = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return Groom(
        points=np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3),
        diameters=np.ascontiguousarray(diameters, dtype=np.float32).reshape(-1),
        offsets=offsets,
    )


def validate_groom(groom: Groom, where: str) -> Groom:
    """Check that ``groom`` is usable and return it; otherwise raise InputError naming ``where``.

    A usable groom has at least one strand, every strand at least two points and a non-zero
    length, every position finite and every diameter finite and positive.
    """
    _check_layout(groom, where)
    _check_point_counts(groom, where)
    _check_finite_points(groom, where)
    _check_diameters(groom, where)
    _check_strand_lengths(groom, where)
    return groom


def _check_layout(groom: Groom, where: str) -> None:
    """Array shapes and offsets agree with each other, and there is something in them."""
    points, diameters, offsets = groom.points, groom.diameters, groom.offsets
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{where}: points have shape {points.shape}, expected (P, 3)")
    if diameters.shape != (len(points),):
        raise InputError(
            f"{where}: {diameters.size} diameters for {len(points)} points; expected one per point"
        )
    if offsets.ndim != 1 or len(offsets) < 2 or len(points) == 0:
        raise InputError(f"{where}: empty groom (no strands)")
    if offsets[0] != 0 or offsets[-1] != len(points) or np.any(np.diff(offsets) < 0):
        raise InputError(f"{where}: strand offsets do not cover the {len(points)} points in order")


def _check_point_counts(groom: Groom, where: str) -> None:
    """Every strand has at least two points (one segment)."""
    counts = np.diff(groom.offsets)
    short = np.flatnonzero(counts < 2)
    if short.size:
        s = int(short[0])
        raise InputError(
            f"{where}: strand {s} has {counts[s]} point(s); a strand needs at least 2"
            + _and_more(short.size)
        )


def _check_finite_points(groom: Groom, where: str) -> None:
    """No position is NaN or infinite."""
    bad = np.flatnonzero(~np.isfinite(groom.points).all(axis=1))
    if bad.size:
        p = int(bad[0])
        s = _strand_of_point(groom, p)
        raise InputError(
            f"{where}: strand {s} point {p - groom.offsets[s]} is not finite "
            f"({_format_point(groom.points[p])})" + _and_more(bad.size, "points")
        )


def _check_diameters(groom: Groom, where: str) -> None:
    """Every diameter is finite and positive."""
    d = groom.diameters
    bad = np.flatnonzero(~(np.isfinite(d) & (d > 0)))
    if bad.size:
        p = int(bad[0])
        s = _strand_of_point(groom, p)
        raise InputError(
            f"{where}: strand {s} point {p - groom.offsets[s]} has diameter {d[p]:g}; "
            "diameters must be positive" + _and_more(bad.size, "points")
        )


def _check_strand_lengths(groom: Groom, where: str) -> None:
    """No strand has all its points at one place (zero length: nothing to draw or shade)."""
    p0, p1, _, _, strand = groom.segments()
    moves = np.any(p0 != p1, axis=1)
    strand_moves = np.zeros(groom.n_strands, dtype=bool)
    strand_moves[strand[moves]] = True
    still = np.flatnonzero(~strand_moves)
    if still.size:
        raise InputError(f"{where}: strand {int(still[0])} has zero length" + _and_more(still.size))


def _strand_of_point(groom: Groom, p: int) -> int:
    """The strand that point ``p`` belongs to."""
    return int(np.searchsorted(groom.offsets, p, side="right") - 1)


def _format_point(p: np.ndarray) -> str:
    return " ".join(f"{v:g}" for v in p)


def _and_more(n_bad: int, what: str = "strands") -> str:
    """A suffix saying how many other items have the same problem, so one message shows the extent."""
    return f" (and {n_bad - 1} more {what})" if n_bad > 1 else ""


@contextmanager
def write_atomically(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success move it onto ``path``, else delete it.

    The temporary file keeps ``path``'s suffix so that format-sniffing writers (USD) pick the same
    format, and lives in the same directory so that the final ``os.replace`` is atomic.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise InputError(f"{target}: directory {directory} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".tmp{target.suffix}",
                                    dir=directory)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, _default_file_mode())  # mkstemp makes it private; give it a normal file's mode
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _default_file_mode() -> int:
    """The mode a newly created file gets under the current umask."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask
