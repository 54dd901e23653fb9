"""The in-memory groom: strands as polylines of control points with per-point diameters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Groom:
    """A set of fibres, each a polyline.

    Strand ``s`` is ``points[offsets[s]:offsets[s+1]]``; every strand has at least two points.
    ``diameters`` is the fibre diameter at each point, in scene units. Nothing here is traced:
    grooms are per-scene data, read or generated once.
    """

    points: np.ndarray  # (P, 3) float32
    diameters: np.ndarray  # (P,) float32
    offsets: np.ndarray  # (S + 1,) int64, offsets[0] == 0, offsets[-1] == P

    @property
    def n_strands(self) -> int:
        return len(self.offsets) - 1

    @property
    def n_points(self) -> int:
        return len(self.points)

    def strand_points(self, s: int) -> np.ndarray:
        return self.points[self.offsets[s] : self.offsets[s + 1]]

    def strand_range(self, first: int, end: int) -> "Groom":
        """The strands ``first`` to ``end - 1`` as a groom of their own."""
        start, stop = self.offsets[first], self.offsets[end]
        return Groom(self.points[start:stop], self.diameters[start:stop], self.offsets[first : end + 1] - start)

    def segments(self):
        """All line segments: ``(p0, p1, d0, d1, strand_id)``, shapes (G,3), (G,3), (G,), (G,), (G,)."""
        counts = np.diff(self.offsets)
        strand_of_point = np.repeat(np.arange(self.n_strands), counts)
        is_start = np.ones(self.n_points, dtype=bool)
        is_start[self.offsets[1:] - 1] = False  # the last point of a strand starts no segment
        first = np.nonzero(is_start)[0]
        return (
            self.points[first],
            self.points[first + 1],
            self.diameters[first],
            self.diameters[first + 1],
            strand_of_point[first].astype(np.int32),
        )


def strand_random(strand_id: np.ndarray) -> np.ndarray:
    """A uniform number in [0, 1) fixed per strand id (splitmix32-style integer hash).

    Used for per-strand variation in shading (the glint angle): deterministic, so a strand keeps
    its glints from render to render and from one fit iteration to the next.
    """
    x = np.asarray(strand_id, dtype=np.uint64) + np.uint64(0x9E3779B9)
    x = (x ^ (x >> np.uint64(16))) * np.uint64(0x85EBCA6B) & np.uint64(0xFFFFFFFF)
    x = (x ^ (x >> np.uint64(13))) * np.uint64(0xC2B2AE35) & np.uint64(0xFFFFFFFF)
    x = x ^ (x >> np.uint64(16))
    return (x.astype(np.float64) / 2.0**32).astype(np.float32)
