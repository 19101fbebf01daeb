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


@pytest.fixture
def x64():
    """Exact comparisons in float64 for the duration of one test."""
    with jax.enable_x64(True):
        yield
