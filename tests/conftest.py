"""Test-session settings: one JAX compilation cache for the whole session, so that the many fits
and renders of equal shapes compile once (a fresh folder: nothing carries over between sessions)."""

import pytest

from afhfit.fit.solve import enable_compilation_cache


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(tmp_path_factory):
    enable_compilation_cache(str(tmp_path_factory.mktemp("jax-cache")))
