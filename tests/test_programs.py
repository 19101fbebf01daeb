"""Lowered programs kept on disk (`rewardrisk.compute.programs`): a program is traced once per key and
argument signature, read back bit for bit the same, and never kept for what is not plain data."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_trading import minute_csv

from rewardrisk import envs
from rewardrisk.compute import programs
from rewardrisk.training import Trainer, paper_config
from rewardrisk.training.engines import CompiledRuns, program_key


@pytest.fixture
def kept(tmp_path, monkeypatch):
    """A fresh programs directory for the test (JAX's cache directory setting, restored after)."""
    monkeypatch.delenv("MUTANT_UNDER_TEST", raising=False)
    monkeypatch.delenv(programs.SWITCH, raising=False)
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
    yield tmp_path / "jax-programs"
    jax.config.update("jax_compilation_cache_dir", before)


@dataclasses.dataclass(frozen=True)
class State:  # a dataclass of another module than this package's: undescribable
    x: int = 0


def test_describe_is_the_data_and_refuses_code(tmp_path):
    bandit = envs.make("bandit")
    assert programs.describe(bandit) == programs.describe(envs.make("bandit"))
    assert programs.describe(envs.make("bridge")) != programs.describe(envs.make("bridge", absorbing_termination=True))
    # a price file rewritten under the same name is another env: an env is described by its data
    minute_csv(tmp_path / "p.csv", days=("2020-03-02", "2020-03-03", "2020-03-04"), bars=70, seed=0)
    before = programs.describe(envs.make(f"trading:{tmp_path / 'p.csv'}", validation_per_month=0))
    minute_csv(tmp_path / "p.csv", days=("2020-03-02", "2020-03-03", "2020-03-04"), bars=70, seed=1)
    assert programs.describe(envs.make(f"trading:{tmp_path / 'p.csv'}", validation_per_month=0)) != before
    a = np.arange(4.0)
    assert programs.describe(a) != programs.describe(a + 1e-9)  # arrays by their bytes
    assert programs.describe(a) != programs.describe(a.astype(np.float32))
    assert programs.describe({"b": 1, "a": (1.0, "x")}) == programs.describe({"a": (1.0, "x"), "b": 1})
    for code in (lambda x: x, State(), object()):
        with pytest.raises(programs.Undescribable):
            programs.describe(code)
    assert programs.key_of(bandit, lambda x: x) is None


def counted(calls):
    def f(x, tree):
        calls.append(1)  # runs only while tracing
        return {"y": jnp.sin(x) * tree["scale"] + tree["shift"][0]}

    return f


def test_a_kept_program_is_traced_once_and_read_back_the_same(kept):
    x = jnp.linspace(0.0, 1.0, 5)
    tree = {"scale": jnp.float32(2.0), "shift": (jnp.ones(5),)}
    calls = []
    first = programs.CachedProgram(counted(calls), "test-key", "test")(x, tree)
    assert len(calls) == 1 and len(list(kept.glob(f"test-*{programs.SUFFIX}"))) == 1
    again = programs.CachedProgram(counted(calls), "test-key", "test")  # as a new process would
    out = again(x, tree)
    assert len(calls) == 1  # read from disk, not traced
    np.testing.assert_array_equal(np.asarray(out["y"]), np.asarray(first["y"]))
    again(x[:3], {"scale": jnp.float32(2.0), "shift": (jnp.ones(3),)})  # another signature: traced and kept
    assert len(calls) == 2 and len(list(kept.glob(f"test-*{programs.SUFFIX}"))) == 2
    programs.CachedProgram(counted(calls), "other-key", "test")(x, tree)  # another key: traced
    assert len(calls) == 3
    second = jax.devices()[1]  # one lowered program serves every device, each compiled where its inputs are
    moved = programs.CachedProgram(counted(calls), "test-key", "test")(*jax.device_put((x, tree), second))
    assert len(calls) == 3 and moved["y"].devices() == {second}
    np.testing.assert_array_equal(np.asarray(moved["y"]), np.asarray(first["y"]))


def test_a_damaged_file_is_traced_again_and_replaced(kept):
    x = jnp.arange(3.0)
    tree = {"scale": jnp.float32(1.0), "shift": (jnp.zeros(3),)}
    calls = []
    programs.CachedProgram(counted(calls), "k", "test")(x, tree)
    (path,) = kept.glob(f"test-*{programs.SUFFIX}")
    path.write_bytes(b'{"types": []}\nnot a program')
    out = programs.CachedProgram(counted(calls), "k", "test")(x, tree)
    assert len(calls) == 2 and path.read_bytes() != b'{"types": []}\nnot a program'
    np.testing.assert_allclose(np.asarray(out["y"]), np.sin(np.arange(3.0)), rtol=1e-6)
    path.write_bytes(b'{"types": ["os:system"]}\n')  # a file may only name this package's (and optax's) types
    programs.CachedProgram(counted(calls), "k", "test")(x, tree)
    assert len(calls) == 3


def test_nothing_is_kept_without_a_key_a_cache_or_under_a_mutant(kept, monkeypatch):
    x, tree = jnp.arange(3.0), {"scale": jnp.float32(1.0), "shift": (jnp.zeros(3),)}
    calls = []
    programs.CachedProgram(counted(calls), None, "test")(x, tree)
    monkeypatch.setenv(programs.SWITCH, "0")
    programs.CachedProgram(counted(calls), "k", "test")(x, tree)
    monkeypatch.delenv(programs.SWITCH)
    monkeypatch.setenv("MUTANT_UNDER_TEST", "rewardrisk.x__mutmut_1")
    programs.CachedProgram(counted(calls), "k", "test")(x, tree)
    assert len(calls) == 3 and not kept.exists()


def test_a_trainer_is_keyed_by_its_data_and_a_given_algorithm_is_not_kept(kept):
    from rewardrisk.rl import get_algorithm
    from rewardrisk.training.engines import CompiledRuns

    config = paper_config("bandit", "rmad-ppo", total_steps=800, batch_size=400)
    assert program_key(Trainer(config)) == program_key(Trainer(config))
    assert program_key(Trainer(config)) != program_key(Trainer(config.with_overrides({"ppo": {"learning_rate": 1e-4}})))
    assert program_key(Trainer(config)) != program_key(Trainer(config, one_run=True))
    assert program_key(Trainer(config, algorithm=get_algorithm("rmad-ppo"))) is None
    engine = CompiledRuns(Trainer(config), 1)
    state = engine.init(np.arange(2))
    levels = jnp.asarray([0.1, 0.4], jnp.float32)
    first = engine.chunk_program(2)(state, levels)
    second = CompiledRuns(Trainer(config), 1).chunk_program(2)(state, levels)  # read back
    assert {p.name.split("-")[0] for p in kept.iterdir()} == {"init", "chunk"}
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    plain = jax.jit(jax.vmap(lambda s, lv: Trainer(config).run(s, lv, 2)))(state, levels)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(plain)):  # the kept program is the program
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_simulators_state_in_a_programs_trees_is_kept_when_it_has_nothing_static(kept):
    """A JAX suite's state classes (gymnax's and Brax's pytree dataclasses) ride in a training's carry:
    its programs are kept and read back bitwise, as the bundled envs' are."""
    config = paper_config("gymnax:CartPole-v1", "ppo", total_steps=256, batch_size=128)
    engine = CompiledRuns(Trainer(config), 1)
    state = engine.init(np.arange(2))
    assert type(state.env.state.inner.env).__module__.startswith("gymnax.")
    first = engine.chunk_program(1)(state, jnp.zeros(2, jnp.float32))
    assert {p.name.split("-")[0] for p in kept.iterdir()} == {"init", "chunk"}
    second = CompiledRuns(Trainer(config), 1).chunk_program(1)(state, jnp.zeros(2, jnp.float32))  # read back
    assert type(second[0].env.state.inner.env) is type(first[0].env.state.inner.env)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    def node(module: str, static: bool) -> dict:
        kind = dataclasses.make_dataclass("Node", ["x", "tag"])
        kind.__module__ = module
        data, meta = (["x"], ["tag"]) if static else (["x", "tag"], [])
        jax.tree_util.register_dataclass(kind, data_fields=data, meta_fields=meta)
        return programs._nodes([jax.tree.structure(kind(jnp.zeros(1), "a" if static else None))])

    assert programs._keepable(node("brax.base", static=False), serialised=True)
    assert not programs._keepable(node("brax.base", static=True), serialised=True)  # its static fields: not written
    assert not programs._keepable(node("somewhere.else", static=False), serialised=False)
    assert programs._keepable(node("rewardrisk.x", static=True), serialised=False)  # an input's tree is only keyed


def test_an_error_while_tracing_is_the_functions_own(kept):
    """A program that fails to trace is not kept, and its error reaches the caller as jax.jit raises it."""
    with pytest.raises(TypeError, match="dot_general requires contracting dimensions to have the same shape"):
        programs.CachedProgram(lambda a, b: a @ b, "k", "test")(jnp.ones(3), jnp.ones(4))
    assert not kept.exists() or not list(kept.glob(f"*{programs.SUFFIX}"))
