"""Test-session settings.

- One JAX compilation cache (AFHFIT_JAX_CACHE) and one precomputation cache (AFHFIT_CACHE) for
  the whole run, shared by the xdist workers and by the command lines and the notebook the tests
  start, so that fits and renders of equal shapes compile once and scenes are prepared once;
  fresh folders per run, so that nothing carries over between runs (a run here costs what it
  costs on a fresh CI machine).
- The slow tests (marked ``slow``) first: with the files spread over the workers, the longest
  ones then start at once instead of ending the run alone.
"""

import os
import tempfile
import uuid
from pathlib import Path

import pytest

from afhfit.fit.solve import enable_compilation_cache


def pytest_configure(config):
    run = getattr(config, "workerinput", {}).get("testrunuid") or uuid.uuid4().hex
    folder = Path(tempfile.gettempdir()) / f"afhfit-tests-{run}"
    (folder / "jax").mkdir(parents=True, exist_ok=True)
    os.environ["AFHFIT_JAX_CACHE"] = str(folder / "jax")
    os.environ["AFHFIT_CACHE"] = str(folder / "precompute")
    enable_compilation_cache(str(folder / "jax"))


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: slow files first, in order
