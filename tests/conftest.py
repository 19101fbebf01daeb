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


# Compiled programs are cached on disk for this test session only (a fresh directory per run,
# shared by the xdist workers and the CLI subprocesses that tests start): every program still
# compiles once per session, and identical ones are not compiled again.
_SESSION = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
_CACHE = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"rewardrisk-test-jax-cache-{_SESSION}")
os.environ["REWARDRISK_CACHE_DIR"] = _CACHE
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# Two CPU devices in every test process, so that spreading runs over devices is tested in-process;
# one is used unless a test asks for more (each device compiles its own copy of a program).
jax.config.update("jax_num_cpu_devices", 2)
os.environ["REWARDRISK_DEVICES"] = "1"
