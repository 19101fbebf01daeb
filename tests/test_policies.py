"""Policies, critic and the LAPACK-free orthogonal initialiser."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rewardrisk.rl.networks import CategoricalPolicy, GaussianPolicy, critic, init_critic, orthogonal


@pytest.mark.parametrize("shape", [(2, 64), (64, 64), (64, 1), (64, 8)])
def test_orthogonal_is_orthonormal_with_gain(shape):
    w = np.asarray(orthogonal(jax.random.PRNGKey(0), shape, 2.0), float)
    gram = w.T @ w if shape[0] >= shape[1] else w @ w.T
    np.testing.assert_allclose(gram, 4.0 * np.eye(len(gram)), atol=1e-5)


def test_orthogonal_is_haar_not_biased():
    """Entries of Haar-random orthogonal 8x8 matrices have mean 0 and variance 1/8."""
    ws = jax.vmap(lambda k: orthogonal(k, (8, 8)))(jax.random.split(jax.random.PRNGKey(1), 4000))
    ws = np.asarray(ws)
    assert abs(ws.mean()) < 0.005
    np.testing.assert_allclose(ws.var(), 1 / 8, rtol=0.02)
    assert abs(np.mean(np.diagonal(ws, axis1=1, axis2=2))) < 0.01  # no sign bias on the diagonal


def test_vmapped_init_does_not_deadlock():
    """Several LAPACK QR calls in one vmapped init hung XLA:CPU on 2 cores."""
    code = (
        "import jax; from rewardrisk.training import Trainer, paper_config;"
        "t = Trainer(paper_config('noisy-point-reacher', 'trpo'));"
        "jax.block_until_ready(jax.jit(jax.vmap(t.init))(jax.random.split(jax.random.PRNGKey(0), 4))); print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


def test_gaussian_policy_log_prob_entropy_kl():
    pol = GaussianPolicy(2, log_std_init=-0.5, mean_bias=0.3)
    params = pol.init(jax.random.PRNGKey(0), 3)
    obs = jnp.zeros((5, 3))
    mean, log_std = pol.distribution(params, obs)
    np.testing.assert_allclose(mean, 0.3, atol=1e-6)  # zero input: the output bias
    a = jnp.full((5, 2), 0.8)
    z = (0.8 - 0.3) / np.exp(-0.5)
    expected = 2 * (-0.5 * z**2 + 0.5 - 0.5 * np.log(2 * np.pi))
    np.testing.assert_allclose(pol.log_prob((mean, log_std), a), expected, rtol=1e-5)
    np.testing.assert_allclose(pol.entropy((mean, log_std)), 2 * (-0.5 + 0.5 * np.log(2 * np.pi * np.e)), rtol=1e-6)
    np.testing.assert_allclose(pol.kl((mean, log_std), (mean, log_std)), 0.0, atol=1e-7)
    other = (mean + 1.0, log_std)
    np.testing.assert_allclose(pol.kl((mean, log_std), other), 2 * 0.5 / np.exp(-1.0), rtol=1e-5)


def test_fixed_std_gets_no_gradient():
    pol = GaussianPolicy(1, log_std_init=-2.0, trainable_std=False)
    params = pol.init(jax.random.PRNGKey(0), 2)
    g = jax.grad(lambda p: jnp.sum(pol.log_prob(pol.distribution(p, jnp.ones((4, 2))), jnp.ones((4, 1)))))(params)
    assert float(jnp.abs(g["log_std"]).sum()) == 0.0


def test_categorical_policy():
    pol = CategoricalPolicy(3)
    params = pol.init(jax.random.PRNGKey(0), 2)
    logits = pol.distribution(params, jnp.zeros((4, 2)))
    np.testing.assert_allclose(jnp.exp(logits).sum(-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(pol.entropy(logits), np.log(3), rtol=1e-2)  # near-uniform at init
    samples = pol.sample(jax.random.PRNGKey(1), jnp.log(jnp.array([[0.2, 0.3, 0.5]]).repeat(20000, 0)))
    np.testing.assert_allclose(np.bincount(np.asarray(samples), minlength=3) / 20000, [0.2, 0.3, 0.5], atol=0.015)


def test_critic_has_one_output_per_channel():
    params = init_critic(jax.random.PRNGKey(0), 4, 2)
    assert critic(params, jnp.ones((7, 4))).shape == (7, 2)


@pytest.mark.parametrize(
    "policy", [GaussianPolicy(3, log_std_init=-0.5), CategoricalPolicy(5)], ids=["gaussian", "categorical"]
)
def test_numpy_forward_is_the_jax_forward_and_noise_makes_the_sample(policy):
    """The host rollout's per-step call (numpy) against the compiled one (jnp): the same
    distribution, action and log-probability to float32 rounding; a sample from precomputed
    noise is the one sample(key, ...) draws (the categorical's exactly: argmax of Gumbel noise)."""
    params = policy.init(jax.random.PRNGKey(0), 6)
    params = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(1), x.shape), params)
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(2), (7, 6)))
    keys = jax.random.split(jax.random.PRNGKey(3), 50)
    dist = policy.distribution(params, jnp.asarray(obs))
    host = jax.tree.map(np.asarray, params)
    dist_np = policy.distribution(host, obs, np)
    for a, b in zip(jax.tree.leaves(dist), jax.tree.leaves(dist_np)):
        assert type(b) is np.ndarray and b.dtype == np.float32  # numpy throughout: no JAX dispatch per host step
        np.testing.assert_allclose(b, np.asarray(a), rtol=1e-5, atol=1e-6)
    for key in keys:
        noise = policy.noise(key, (7,))
        sampled = np.asarray(policy.sample(key, dist))
        if policy.discrete:
            np.testing.assert_array_equal(np.asarray(policy.sample_with(dist, noise)), sampled)
            np.testing.assert_array_equal(policy.sample_with(dist_np, np.asarray(noise), np), sampled)
        else:
            np.testing.assert_allclose(
                policy.sample_with(dist_np, np.asarray(noise), np), sampled, rtol=1e-5, atol=1e-6
            )
        np.testing.assert_allclose(
            policy.log_prob(dist_np, np.asarray(sampled), np), np.asarray(policy.log_prob(dist, sampled)), rtol=1e-5
        )


def test_numpy_log_softmax_shifts_each_row_by_its_own_largest_logit():
    """Rows of logits 600 apart: shifted by any other constant than the row's own largest logit,
    one row's exponentials underflow (float32) and its log-probabilities are no longer finite."""
    layer = {"w": np.array([[300.0, 301.0, 299.0], [0.0, 0.0, 0.0]], np.float32), "b": np.zeros(3, np.float32)}
    obs = np.array([[1.0, 0.0], [-1.0, 0.0], [0.5, 0.0]], np.float32)
    policy = CategoricalPolicy(3)
    dist_np = policy.distribution({"mlp": [layer]}, obs, np)
    dist = policy.distribution(jax.tree.map(jnp.asarray, {"mlp": [layer]}), jnp.asarray(obs))
    assert np.isfinite(dist_np).all() and dist_np.dtype == np.float32
    np.testing.assert_allclose(np.exp(dist_np).sum(axis=-1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(dist_np, np.asarray(dist), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(
        dist_np[1], np.asarray(jax.nn.log_softmax(jnp.array([-300.0, -301.0, -299.0]))), rtol=1e-6
    )


def test_numpy_critic_is_the_jax_critic():
    params = init_critic(jax.random.PRNGKey(0), 4, 3)
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (5, 4)))
    values = critic(jax.tree.map(np.asarray, params), obs, np)
    assert type(values) is np.ndarray  # the host path's values: numpy throughout, no JAX dispatch
    assert values.shape == (5, 3) and values.dtype == np.float32
    np.testing.assert_allclose(values, np.asarray(critic(params, jnp.asarray(obs))), rtol=1e-5, atol=1e-6)


def test_the_mode_is_the_gaussians_mean_and_the_categoricals_most_likely_action():
    gaussian = GaussianPolicy(2)
    mean = jnp.array([[0.5, -1.0], [2.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(gaussian.mode((mean, jnp.zeros_like(mean)))), np.asarray(mean))
    categorical = CategoricalPolicy(3)
    logits = jnp.log(jnp.array([[[0.2, 0.5, 0.3], [0.6, 0.1, 0.3]], [[0.1, 0.2, 0.7], [0.3, 0.3, 0.4]]]))
    assert np.asarray(categorical.mode(logits)).tolist() == [[1, 0], [2, 2]]  # over the last axis, batch kept


def test_each_kind_of_env_gets_its_rollout():
    from rewardrisk.envs.base import FunctionalEnv
    from rewardrisk.envs.host import HostEnv
    from rewardrisk.rl.host_rollout import HostRollout
    from rewardrisk.rl.rollout import ScanRollout, rollout_type

    assert rollout_type(FunctionalEnv) is ScanRollout and ScanRollout.compiled
    assert rollout_type(HostEnv) is HostRollout and not HostRollout.compiled


def test_per_state_quantities_reduce_the_action_axis_only_on_a_rollouts_t_e_batch():
    """On [T, E, A] distributions (a rollout's shape) each quantity is per state, [T, E], by hand."""
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(3), size=(2, 4))
    other = rng.dirichlet(np.ones(3), size=(2, 4))
    categorical = CategoricalPolicy(3)
    old, new = jnp.log(jnp.asarray(probs)), jnp.log(jnp.asarray(other))
    np.testing.assert_allclose(categorical.kl(old, new), np.sum(probs * np.log(probs / other), -1), rtol=1e-5)
    np.testing.assert_allclose(categorical.entropy(old), -np.sum(probs * np.log(probs), -1), rtol=1e-5)
    noise = jnp.asarray(rng.gumbel(size=(2, 4, 3)))
    for xp in (jnp, np):
        drawn = categorical.sample_with(
            old if xp is jnp else np.log(probs), noise if xp is jnp else np.asarray(noise), xp
        )
        assert np.asarray(drawn).tolist() == np.argmax(np.log(probs) + np.asarray(noise), -1).tolist()
    gaussian = GaussianPolicy(3)
    m0, m1 = rng.normal(size=(2, 4, 3)), rng.normal(size=(2, 4, 3))
    s0, s1 = rng.normal(-0.5, 0.2, (2, 4, 3)), rng.normal(-0.5, 0.2, (2, 4, 3))
    kl = np.sum(s1 - s0 + (np.exp(2 * s0) + (m0 - m1) ** 2) / (2 * np.exp(2 * s1)) - 0.5, -1)
    np.testing.assert_allclose(
        gaussian.kl((jnp.asarray(m0), jnp.asarray(s0)), (jnp.asarray(m1), jnp.asarray(s1))), kl, rtol=1e-5
    )
    entropy = np.sum(s0 + 0.5 * np.log(2 * np.pi * np.e), -1)
    np.testing.assert_allclose(gaussian.entropy((jnp.asarray(m0), jnp.asarray(s0))), entropy, rtol=1e-5)


def test_a_gaussian_sample_has_the_distributions_shape_on_any_batch():
    gaussian = GaussianPolicy(2)
    mean = jnp.zeros((3, 4, 2))
    assert gaussian.sample(jax.random.PRNGKey(0), (mean, jnp.zeros_like(mean))).shape == (3, 4, 2)


def _plain_mlp(layers, x):
    for layer in layers[:-1]:
        x = jnp.tanh(x @ layer["w"] + layer["b"])
    return x @ layers[-1]["w"] + layers[-1]["b"]


@pytest.mark.parametrize("bias_products", [False, True])
@pytest.mark.parametrize("obs_size", [2, 15, 16, 40])
def test_an_mlp_has_the_plain_formulas_gradients_and_fisher_products_at_any_width(obs_size, bias_products):
    """Narrow layers (fewer than 16 inputs) take `dense`'s narrow form, and inside `bias_gradients_as_products`
    every layer takes `dense`'s bias product; the values, the gradients of every argument (a critic's
    inputs too) and forward-over-reverse products are the plain formula's."""
    from rewardrisk.rl.networks import bias_gradients_as_products, init_mlp, mlp

    keys = jax.random.split(jax.random.PRNGKey(obs_size), 3)
    layers = init_mlp(keys[0], (obs_size, 64, 64, 3), 1.0)
    x = jax.random.normal(keys[1], (80, obs_size))
    tangent = jax.tree.map(lambda a: jnp.ones_like(a) / a.size, layers)

    def outputs(f):
        loss = lambda p, x: jnp.sum(jnp.sin(f(p, x)))  # noqa: E731
        return f(layers, x), jax.grad(loss, (0, 1))(layers, x), jax.jvp(jax.grad(loss), (layers, x), (tangent, x))[1]

    with bias_gradients_as_products(bias_products):
        ours = outputs(mlp)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6), ours, outputs(_plain_mlp))


@pytest.mark.parametrize("obs_size", [2, 40])
def test_inputs_with_more_batch_axes_and_x64_keep_the_plain_formulas_gradients(obs_size):
    """`dense`'s two forms on inputs of shape [3, 80, obs] (more axes than an update's minibatch), and
    under x64 with float32 arrays (a user's setting): the plain formula's values and gradients, in
    float32."""
    from rewardrisk.rl.networks import bias_gradients_as_products, init_mlp, mlp

    keys = jax.random.split(jax.random.PRNGKey(obs_size), 2)
    layers = init_mlp(keys[0], (obs_size, 64, 3), 1.0)
    x = jax.random.normal(keys[1], (3, 80, obs_size))

    def gradients(f):
        return jax.grad(lambda p, x: jnp.sum(jnp.sin(f(p, x))), (0, 1))(layers, x)

    for x64 in (False, True):
        with jax.enable_x64(x64), bias_gradients_as_products():
            ours = gradients(mlp)
        assert {a.dtype for a in jax.tree.leaves(ours)} == {jnp.dtype(jnp.float32)}
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6), ours, gradients(_plain_mlp))


def test_a_narrow_layers_weight_gradient_is_compiled_as_a_plain_product():
    """The gradient of w in x @ w (x [80, 2]) as XLA compiles it: a product of x's transposed copy
    with the cotangent, contracting the copy's second axis; the plain formula's product contracts the
    first axes of x and of the cotangent. A narrow `mlp` layer takes the first; its numpy path
    stays plain numpy."""
    from rewardrisk.rl.networks import dense, mlp

    x, w, b = jnp.ones((80, 2)), jnp.ones((2, 64)), jnp.zeros(64)

    def weight_gradient_products(layer, x=x, w=w):
        grad = jax.jit(jax.grad(lambda w, x: jnp.sum(jnp.tanh(layer(x, w, b)))))
        hlo = grad.lower(w, x).compile().as_text()
        shape = ",".join(map(str, w.shape))
        lines = [line for line in hlo.splitlines() if f"= f32[{shape}]{{1,0}} dot(" in line]
        return [line.split("lhs_contracting_dims=")[1].split(", metadata")[0] for line in lines]

    assert weight_gradient_products(lambda x, w, b: dense(x, w, b, True, False)) == ["{1}, rhs_contracting_dims={0}"]
    assert weight_gradient_products(lambda x, w, b: x @ w + b) == ["{0}, rhs_contracting_dims={0}"]
    assert weight_gradient_products(lambda x, w, b: mlp([{"w": w, "b": b}], x)) == ["{1}, rhs_contracting_dims={0}"]
    wide = weight_gradient_products(lambda x, w, b: mlp([{"w": w, "b": b}], x), jnp.ones((80, 64)), jnp.ones((64, 64)))
    assert wide == ["{0}, rhs_contracting_dims={0}"]  # a wide layer keeps the plain formula
    layer = {"w": np.ones((2, 64), np.float32), "b": np.zeros(64, np.float32)}
    assert type(mlp([layer], np.ones((80, 2), np.float32), np)) is np.ndarray  # the host's numpy path stays numpy


def test_inside_bias_gradients_as_products_a_bias_gradient_is_compiled_as_a_product():
    """The gradient of b in tanh(x @ w + b) (x [80, 64]) as XLA compiles it: a reduce over the batch
    outside the switch, a product with a column of ones inside it (and no reduce). The switch holds
    only while its block runs, an exception's included, and leaves the host's numpy path numpy."""
    from rewardrisk.rl import networks
    from rewardrisk.rl.networks import bias_gradients_as_products, mlp

    x, w, b = jnp.ones((80, 64)), jnp.ones((64, 64)) / 64, jnp.zeros(64)

    def bias_gradient_ops(enabled):
        with bias_gradients_as_products(enabled):
            grad = jax.jit(jax.grad(lambda b: jnp.sum(jnp.tanh(mlp([{"w": w, "b": b}], x)))))
            hlo = grad.lower(b).compile().as_text()
        ops = [line.split("=", 1)[1].split("(")[0].strip() for line in hlo.splitlines() if " = " in line]
        return [op.split()[-1] for op in ops if op.split()[-1] in ("dot", "reduce", "reduce-window")]

    assert bias_gradient_ops(False) == ["dot", "reduce"]  # the forward product, the bias's sum
    assert bias_gradient_ops(True) == ["dot", "dot"]
    assert networks._BIAS_PRODUCTS.get() is False
    with pytest.raises(ValueError), bias_gradients_as_products():
        assert networks._BIAS_PRODUCTS.get() is True
        raise ValueError
    assert networks._BIAS_PRODUCTS.get() is False
    layer = {"w": np.ones((64, 64), np.float32), "b": np.zeros(64, np.float32)}
    with bias_gradients_as_products():
        assert type(mlp([layer, layer], np.ones((80, 64), np.float32), np)) is np.ndarray
