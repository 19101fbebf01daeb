import os
import uuid
from pathlib import Path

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
# one is used unless a test asks for more (the second device's copy of a program loaded from the
# cache the first one's compile filled, as the CLI's are: `share_cpu_executables`).
jax.config.update("jax_num_cpu_devices", 2)
from rewardrisk.compute.devices import share_cpu_executables  # noqa: E402  (after the cache's settings)

share_cpu_executables()
os.environ["REWARDRISK_DEVICES"] = "1"


# The default suite compiles fast: XLA's backend optimisation off and its older CPU code generator
# (the loop emitters, not the fusion emitters). Compiling is most of its time, and what it checks is
# what the programs compute, not how fast: together they take its 8 min to 6 on this machine. The
# slow suite, which CI runs too, compiles as users' programs do. Set before any backend starts; the
# workers and the CLI subprocesses that tests start inherit it, so every process of a session
# compiles alike. One difference is tested: the older generator rounds a block of 2 runs and one of
# 3 differently in the last bit, so runs split over devices are bitwise equal only as users compile
# (the `compiled_as_users` fixture below).
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"


def pytest_configure(config):
    if config.option.markexpr == "not slow" and FAST_COMPILE not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()


@pytest.fixture
def compiled_as_users() -> bool:
    """Whether this session compiles as users' programs do (False under FAST_COMPILE)."""
    return FAST_COMPILE not in os.environ.get("XLA_FLAGS", "")


def _session_owns_cache() -> bool:
    """The cache directory is this session's own (not a caller's), removed at its end."""
    return os.path.basename(_CACHE).startswith("rewardrisk-test-jax-cache-") and "MUTANT_UNDER_TEST" not in os.environ


def pytest_sessionfinish(session, exitstatus):
    """The session's compilation cache and shared fixtures go with the session (the controller,
    after its workers)."""
    if _session_owns_cache() and "PYTEST_XDIST_WORKER" not in os.environ:
        import shutil

        shutil.rmtree(_CACHE, ignore_errors=True)
        shutil.rmtree(_CACHE + "-programs", ignore_errors=True)  # rewardrisk.compute.programs' lowered programs
        shutil.rmtree(_CACHE + "-tiny", ignore_errors=True)


@pytest.fixture(scope="session")
def tiny_sweep(tmp_path_factory):
    """The tiny bandit sweep (`test_sweep.TINY`, written to tiny.toml beside its out directory): the
    reference the sweep, figure, fault and resume tests compare with. Run once per test session,
    by whichever worker needs it first, into a directory the workers share; each worker gets its
    own copy. -> (out directory, index). Tests copy it before they damage or change it."""
    import fcntl
    import shutil

    from test_sweep import TINY

    from rewardrisk.experiments.config import load_config
    from rewardrisk.experiments.store import ResultsStore
    from rewardrisk.experiments.sweep import sweep

    root = tmp_path_factory.mktemp("tiny")
    if not _session_owns_cache():  # a cache that outlives the session (`make mutate`'s): no sharing
        (root / "tiny.toml").write_text(TINY)
        sweep(load_config(root / "tiny.toml"), root / "out", progress=False, echo=lambda _: None)
        return root / "out", ResultsStore(root / "out").index()
    shared = Path(_CACHE + "-tiny")
    shared.mkdir(parents=True, exist_ok=True)
    with open(shared / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other worker waits for the first one's sweep
        if not (shared / "done").exists():
            (shared / "tiny.toml").write_text(TINY)
            sweep(load_config(shared / "tiny.toml"), shared / "out", progress=False, echo=lambda _: None)
            (shared / "done").touch()
    shutil.copy(shared / "tiny.toml", root / "tiny.toml")
    shutil.copytree(shared / "out", root / "out")
    return root / "out", ResultsStore(root / "out").index()  # the index the sweep returned
