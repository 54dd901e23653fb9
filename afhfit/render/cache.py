"""The on-disk cache of the per-scene precomputation: self-checking npz entries.

An entry is ``<kind>-<key>.npz`` under :func:`cache_directory`: named arrays, plus what lets a
reader trust it without trusting the file system:

    __format__    FORMAT_VERSION of the code that wrote it (older layouts are "outdated")
    __kind__, __key__  what it was written for (an entry copied over another's name is "foreign")
    __checksum__  sha256 over every array's name, dtype, shape and bytes (:func:`checksum`)

An entry that cannot be read (cut short by a crash or a full disk, an interrupted copy, garbage),
or that fails one of those checks, is reported in one line on stderr and treated as absent: the
caller recomputes it and :meth:`Cache.save_arrays` overwrites it. Writes are atomic
(afhfit/io/atomic.py), so a reader never sees half of an entry written by this code.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_output
from ..shading.base import WIDTH_PARTS
from .fragments import Fragments

FORMAT_VERSION = 7  # 1: no metadata; 2: no parts of the width; 3: blocked counts only; 4: no fragment segment; 5: no crossing angles; 6: sin^2 of the crossing angle; bump on a change of layout or meaning
FRAGMENT_FIELDS = ("pixel", "weight", "tangent", "position", "diameter", "strand_id", "segment", "alpha", "seen_across")
LIGHT_ROWS = 3 + WIDTH_PARTS  # one light's rows: the grid's counts in front and behind, the light reaching each part, inclination_per_turn2
RESERVED = ("__format__", "__kind__", "__key__", "__checksum__")


def cache_directory() -> Path:
    """$AFHFIT_CACHE/render, default ~/.cache/afhfit/render."""
    return Path(os.environ.get("AFHFIT_CACHE") or Path.home() / ".cache" / "afhfit") / "render"


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over each array's name, dtype, shape and bytes, in name order (hex digest)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{array.dtype.str}:{array.shape};".encode())
        h.update(memoryview(array).cast("B") if array.size else b"")
    return h.hexdigest()


class DamagedEntry(Exception):
    """A cache entry that is present but cannot be trusted; the message says why."""


class Cache:
    """Entries ``<kind>-<key>.npz`` in ``directory``: generic arrays (:meth:`load_arrays`,
    :meth:`save_arrays`), and on them the fragments and each light's hair counts."""

    def __init__(self, directory: Path):
        self.directory = Path(directory)

    def path(self, kind: str, key: str) -> Path:
        return self.directory / f"{kind}-{key}.npz"

    def load_arrays(self, kind: str, key: str, require: tuple[str, ...] = ()) -> dict[str, np.ndarray] | None:
        """The arrays saved under (kind, key), or None if there are none or the entry is damaged
        (then reported on stderr, in one line, for the caller to recompute and save again). An
        entry without one of the arrays named in ``require`` counts as damaged."""
        path = self.path(kind, key)
        try:
            arrays = read_entry(path, kind, key)
            missing = [name for name in require if name not in arrays]
            if missing:
                raise DamagedEntry(f"no array {', '.join(missing)}")
            return arrays
        except FileNotFoundError:
            return None
        except DamagedEntry as e:
            why = str(e)
        except Exception as e:  # noqa: BLE001 - whatever numpy or zipfile raise on a bad file (BadZipFile, EOFError, ...)
            why = f"unreadable: {type(e).__name__}: {e}"
        print(f"afhfit: cache entry {path} is damaged ({' '.join(why.split())}); recomputing", file=sys.stderr)
        return None

    def save_arrays(self, kind: str, key: str, **arrays: np.ndarray) -> None:
        """Save ``arrays`` (names not starting with ``__``) under (kind, key), atomically.

        A cache that cannot be written (a full disk, a read-only directory) is reported in one
        line on stderr and otherwise ignored: the result was computed, only its reuse is lost.
        """
        if any(name.startswith("__") for name in arrays):
            raise ValueError(f"cache arrays may not be named with a leading '__': {sorted(arrays)}")
        arrays = {name: np.asarray(array) for name, array in arrays.items()}
        path = self.path(kind, key)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with atomic_output(path) as temporary, open(temporary, "xb") as f:
                np.savez(f, **arrays, __format__=np.array(FORMAT_VERSION), __kind__=np.array(kind),
                         __key__=np.array(key), __checksum__=np.array(checksum(arrays)))
        except OSError as e:
            print(f"afhfit: cannot write cache entry {path} ({e.strerror or e}); continuing without it", file=sys.stderr)

    def load_fragments(self, key: str) -> Fragments | None:
        data = self.load_arrays("fragments", key, require=FRAGMENT_FIELDS + ("stats",))
        if data is None:
            return None
        return Fragments(stats=json.loads(str(data["stats"])), **{name: data[name] for name in FRAGMENT_FIELDS})

    def save_fragments(self, key: str, frags: Fragments) -> None:
        self.save_arrays("fragments", key, stats=np.array(json.dumps(frags.stats)),
                         **{name: getattr(frags, name) for name in FRAGMENT_FIELDS})

    def load_counts(self, key: str) -> np.ndarray | None:
        """One light's (LIGHT_ROWS, F) rows: the fibres in front of each fragment and behind it,
        whether each part of its width is lit, and its inclination_per_turn2 (shading.base.ShadingGeometry)."""
        data = self.load_arrays("counts", key, require=("counts",))
        if data is None:
            return None
        if data["counts"].ndim != 2 or len(data["counts"]) != LIGHT_ROWS:
            print(f"afhfit: cache entry {self.path('counts', key)} is damaged (shape {data['counts'].shape}); recomputing", file=sys.stderr)
            return None
        return data["counts"]

    def save_counts(self, key: str, counts: np.ndarray) -> None:
        self.save_arrays("counts", key, counts=counts)


def read_entry(path: Path, kind: str, key: str) -> dict[str, np.ndarray]:
    """The arrays of the entry at ``path`` after checking its format, kind, key and checksum;
    DamagedEntry if a check fails (reading errors propagate)."""
    loaded = np.load(path, allow_pickle=False)
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise DamagedEntry("not an npz archive")
    with loaded as data:
        everything = {name: data[name] for name in data.files}
    if "__format__" not in everything:
        raise DamagedEntry(f"outdated: no format version, expected {FORMAT_VERSION}")
    version = int(everything["__format__"])
    if version != FORMAT_VERSION:
        raise DamagedEntry(f"outdated: format {version}, expected {FORMAT_VERSION}")
    stored = (str(everything["__kind__"]), str(everything["__key__"]))
    if stored != (kind, key):
        raise DamagedEntry(f"foreign: written for {stored[0]}-{stored[1]}")
    arrays = {name: array for name, array in everything.items() if name not in RESERVED}
    if checksum(arrays) != str(everything["__checksum__"]):
        raise DamagedEntry("checksum mismatch")
    return arrays
