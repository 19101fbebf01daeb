import os

import jax
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "rewardrisk",
    max_examples=60,
    deadline=None,  # first calls compile
    derandomize=True,  # same examples on every run: deterministic CI
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("rewardrisk")
if "MUTANT_UNDER_TEST" in os.environ:  # `make mutate` runs each property test once a mutant: fewer examples
    settings.register_profile("mutation", parent=settings.get_profile("rewardrisk"), max_examples=15)
    settings.load_profile("mutation")


@pytest.fixture
def x64():
    """Exact comparisons in float64 for the duration of one test."""
    with jax.enable_x64(True):
        yield
