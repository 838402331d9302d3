"""Test-wide settings: persistent compilation cache, float32 matmuls, small hypothesis budgets.

Shared fixtures live in `tests/fixtures_*.py` (one module per area); they are loaded as plugins so
compiled functions (the tiny env, the tiny trainer) are built once per test session.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

from hypothesis import HealthCheck, settings  # noqa: E402

from lf2wb_jax.jax_setup import enable_compilation_cache, set_matmul_precision  # noqa: E402

enable_compilation_cache()
set_matmul_precision("highest")

settings.register_profile(
    "ci",
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)
settings.register_profile("dev", max_examples=10, deadline=None, derandomize=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

pytest_plugins = sorted(f"tests.{p.stem}" for p in Path(__file__).parent.glob("fixtures_*.py"))
