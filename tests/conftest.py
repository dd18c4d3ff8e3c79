"""Shared fixtures. JAX runs in float64 (as the physics does); compiled functions are shared per session."""

from __future__ import annotations

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def default_profile():
    from profiles import resolve_profile

    return resolve_profile("fwd-midsize")


@pytest.fixture(scope="session")
def physical_renderer():
    """The physical renderer, compiled once for the whole session."""
    from physics.render import compile_renderer

    return compile_renderer("physical")
