import os
import uuid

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
# The controller names it before it starts the workers, which inherit the name; a cache the
# caller chose (JAX_COMPILATION_CACHE_DIR: `make mutate`'s, shared across mutants) stands.
_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.environ.setdefault(
    "REWARDRISK_TEST_CACHE",
    os.path.join(os.environ.get("TMPDIR", "/tmp"), f"rewardrisk-test-jax-cache-{uuid.uuid4().hex}"),
)
os.environ["REWARDRISK_CACHE_DIR"] = _CACHE
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# Two CPU devices in every test process, so that spreading runs over devices is tested in-process;
# one is used unless a test asks for more (each device compiles its own copy of a program).
jax.config.update("jax_num_cpu_devices", 2)
os.environ["REWARDRISK_DEVICES"] = "1"


def pytest_sessionfinish(session, exitstatus):
    """The session's compilation cache goes with the session (the controller, after its workers)."""
    mine = os.path.basename(_CACHE).startswith("rewardrisk-test-jax-cache-")
    if mine and "PYTEST_XDIST_WORKER" not in os.environ and "MUTANT_UNDER_TEST" not in os.environ:
        import shutil

        shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def tiny_sweep(tmp_path_factory):
    """The tiny bandit sweep (`test_sweep.TINY`, written to tiny.toml beside its out directory), run
    once per test process: the reference the sweep, figure, fault and resume tests compare with.
    -> (out directory, index). Tests copy it before they damage or change it."""
    from test_sweep import TINY

    from rewardrisk.experiments.config import load_config
    from rewardrisk.experiments.sweep import sweep

    root = tmp_path_factory.mktemp("tiny")
    (root / "tiny.toml").write_text(TINY)
    index = sweep(load_config(root / "tiny.toml"), root / "out", progress=False, echo=lambda _: None)
    return root / "out", index
