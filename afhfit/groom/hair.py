"""Cem Yuksel's HAIR file format (http://www.cemyuksel.com/research/hairmodels/).

A 128-byte little-endian header, then the arrays that its flags announce, in this order:
segments (uint16 per strand), points (float32 x3), thickness (float32 per point, the fibre
diameter), transparency (float32 per point), colour (float32 x3 per point). A missing array means
every strand or point takes the header's default.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from afhfit.errors import InputError
from afhfit.groom.common import groom_from_counts, validate_groom, write_atomically
from afhfit.groom.strands import Groom

SIGNATURE = b"HAIR"
HEADER_SIZE = 128
INFO_SIZE = 88
# signature, strands, points, flags, default segments, thickness, transparency, colour[3], info
_HEADER = struct.Struct(f"<4sIIIIfffff{INFO_SIZE}s")
assert _HEADER.size == HEADER_SIZE

HAS_SEGMENTS = 1 << 0
HAS_POINTS = 1 << 1
HAS_THICKNESS = 1 << 2
HAS_TRANSPARENCY = 1 << 3
HAS_COLOR = 1 << 4

MAX_SEGMENTS = np.iinfo(np.uint16).max  # the segments array is uint16


@dataclass(frozen=True)
class HairHeader:
    """The fields of a HAIR header that this program uses."""

    n_strands: int
    n_points: int
    flags: int
    default_segments: int
    default_thickness: float

    def array_sizes(self) -> list[tuple[int, int]]:
        """``(flag, size in bytes)`` of each array the flags announce, in file order."""
        per_array = [
            (HAS_SEGMENTS, 2 * self.n_strands),
            (HAS_POINTS, 12 * self.n_points),
            (HAS_THICKNESS, 4 * self.n_points),
            (HAS_TRANSPARENCY, 4 * self.n_points),
            (HAS_COLOR, 12 * self.n_points),
        ]
        return [(flag, size) for flag, size in per_array if self.flags & flag]


def read_hair(path: str | os.PathLike) -> Groom:
    """Read a HAIR file into a validated Groom; a malformed file raises InputError naming it."""
    where = str(path)
    data = Path(path).read_bytes()
    header = _parse_header(data, where)
    arrays = _split_arrays(data, header, where)
    counts = _points_per_strand(header, arrays, where)
    points = np.frombuffer(arrays[HAS_POINTS], dtype="<f4").reshape(-1, 3)
    diameters = _diameters(header, arrays, where)
    return validate_groom(groom_from_counts(points, diameters, counts), where)


def _parse_header(data: bytes, where: str) -> HairHeader:
    """The header's fields, after checking the signature and that there is a whole header."""
    if len(data) < HEADER_SIZE:
        raise InputError(f"{where}: {len(data)} bytes, shorter than the {HEADER_SIZE}-byte HAIR header")
    signature, n_strands, n_points, flags, default_segments, thickness, *_ = _HEADER.unpack_from(data)
    if signature != SIGNATURE:
        raise InputError(f"{where}: not a HAIR file (signature {signature!r}, expected b'HAIR')")
    if n_strands == 0 or n_points == 0:
        raise InputError(f"{where}: empty groom ({n_strands} strands, {n_points} points)")
    if not flags & HAS_POINTS:
        raise InputError(f"{where}: the header announces no points array")
    return HairHeader(n_strands, n_points, flags, default_segments, thickness)


def _split_arrays(data: bytes, header: HairHeader, where: str) -> dict[int, bytes]:
    """The bytes of each array present, keyed by its flag; the file size must match the header."""
    sizes = header.array_sizes()
    expected = HEADER_SIZE + sum(size for _, size in sizes)
    if len(data) != expected:
        state = "truncated" if len(data) < expected else "has trailing bytes"
        raise InputError(
            f"{where}: file {state}: {len(data)} bytes, but the header ({header.n_strands} strands, "
            f"{header.n_points} points, flags {header.flags:#x}) needs {expected}"
        )
    arrays, start = {}, HEADER_SIZE
    for flag, size in sizes:
        arrays[flag] = data[start : start + size]
        start += size
    return arrays


def _points_per_strand(header: HairHeader, arrays: dict[int, bytes], where: str) -> np.ndarray:
    """Points in each strand (segments + 1), checked against the header's point count."""
    if HAS_SEGMENTS in arrays:
        segments = np.frombuffer(arrays[HAS_SEGMENTS], dtype="<u2").astype(np.int64)
    else:
        segments = np.full(header.n_strands, header.default_segments, dtype=np.int64)
    counts = segments + 1
    if counts.sum() != header.n_points:
        raise InputError(
            f"{where}: the strands' segments add up to {counts.sum()} points, "
            f"but the header says {header.n_points}"
        )
    return counts


def _diameters(header: HairHeader, arrays: dict[int, bytes], where: str) -> np.ndarray:
    """Per-point diameters: the thickness array, or the header's default thickness everywhere."""
    if HAS_THICKNESS in arrays:
        return np.frombuffer(arrays[HAS_THICKNESS], dtype="<f4")
    if not (np.isfinite(header.default_thickness) and header.default_thickness > 0):
        raise InputError(
            f"{where}: no thickness array and default thickness {header.default_thickness:g}; "
            "fibre diameters must be positive"
        )
    return np.full(header.n_points, header.default_thickness, dtype=np.float32)


def write_hair(groom: Groom, path: str | os.PathLike, info: str = "afhfit") -> None:
    """Write ``groom`` as a HAIR file with segments, points and thickness (diameter) arrays."""
    where = str(path)
    validate_groom(groom, where)
    segments = np.diff(groom.offsets) - 1
    if segments.max() > MAX_SEGMENTS:
        s = int(np.argmax(segments))
        raise InputError(
            f"{where}: strand {s} has {segments[s]} segments; HAIR files hold at most {MAX_SEGMENTS}"
        )
    header = _HEADER.pack(
        SIGNATURE, groom.n_strands, groom.n_points, HAS_SEGMENTS | HAS_POINTS | HAS_THICKNESS,
        int(segments[0]), float(groom.diameters[0]), 0.0, 1.0, 1.0, 1.0,  # opaque, white
        info.encode("utf-8")[: INFO_SIZE - 1],  # keep a terminating NUL, as C readers expect
    )
    with write_atomically(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.write(segments.astype("<u2").tobytes())
        f.write(np.ascontiguousarray(groom.points, dtype="<f4").tobytes())
        f.write(np.ascontiguousarray(groom.diameters, dtype="<f4").tobytes())
