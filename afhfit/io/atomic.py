"""Atomic output: write to a temporary file beside the target, then rename it into place.

A rename within one directory is atomic, so a reader sees either the old file or the complete
new one, and a writer that fails (or is interrupted) leaves no half-written file behind.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from typing import Iterator

from ..errors import InputError


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on failure it is removed.

    The temporary name keeps ``path``'s extension, because OpenImageIO, USD and matplotlib choose
    the file format by it.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: cannot write here, no such directory '{path.parent}'")
    temporary = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    try:
        yield temporary
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_output(path) as temporary:
        with open(temporary, "x", encoding="utf-8") as f:
            f.write(text)
