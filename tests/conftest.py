"""Test-session settings.

- One JAX compilation cache for the whole run, shared by the xdist workers and by the command
  lines and the notebook the tests start (AFHFIT_JAX_CACHE), so that fits and renders of equal
  shapes compile once; a fresh folder per run, so nothing carries over between runs.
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
    folder = Path(tempfile.gettempdir()) / f"afhfit-tests-jax-{run}"
    folder.mkdir(exist_ok=True)
    os.environ["AFHFIT_JAX_CACHE"] = str(folder)
    enable_compilation_cache(str(folder))


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: slow files first, in order
