"""Policies and critic (docs/math.md §4): 2x64 tanh MLPs as plain pytrees of arrays.

- Diagonal Gaussian for continuous actions: mean from the MLP (its output bias
  initialised to `mean_bias`), log-std a parameter, trainable or held fixed.
- Categorical ("Boltzmann") for discrete actions: logits from the MLP.
- Critic: a separate 2x64 tanh MLP with one output per advantage channel.
Orthogonal initialisation (gain sqrt 2 hidden, 0.01 policy head, 1 value head).

The forward functions take `xp`, the array module: `jax.numpy` (the default, traced into
the compiled programs) or `numpy`, for the host rollout's one step: an env step on the
host pays a jit call's dispatch (about 60 us once the simulator has run) on every step,
numpy's forward pass of these small nets about half of that. Both are the same function.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

HIDDEN = (64, 64)


def orthogonal(key, shape, gain=1.0):
    """A Haar-random matrix with orthonormal rows or columns, times `gain`.

    Householder QR in plain jnp rather than `jax.nn.initializers.orthogonal`:
    that one calls LAPACK, and several such calls in one vmapped program
    deadlock XLA's CPU runtime on small machines (seen on 2 cores).
    """
    n_in, n_out = shape
    rows, cols = max(n_in, n_out), min(n_in, n_out)
    a = jax.random.normal(key, (rows, cols), jnp.float32)
    index = jnp.arange(rows)

    def reflect(k, carry):
        r, q = carry
        x = jnp.where(index >= k, r[:, k], 0.0)
        alpha = -jnp.where(x[k] >= 0, 1.0, -1.0) * jnp.linalg.norm(x)
        v = x - alpha * (index == k)
        v = v / jnp.maximum(jnp.linalg.norm(v), 1e-30)
        return r - 2.0 * jnp.outer(v, v @ r), q - 2.0 * jnp.outer(q @ v, v)

    r, q = jax.lax.fori_loop(0, cols, reflect, (a, jnp.eye(rows, dtype=jnp.float32)))
    q = q[:, :cols] * jnp.sign(jnp.diagonal(r))  # unique QR with R's diagonal > 0: Q is Haar
    return gain * (q if n_in >= n_out else q.T)


def init_mlp(key, sizes, out_gain):
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        gain = out_gain if i == len(sizes) - 2 else math.sqrt(2.0)
        w = orthogonal(k, (n_in, n_out), gain)
        layers.append({"w": w, "b": jnp.zeros(n_out, jnp.float32)})
    return layers


NARROW = 16  # layers with fewer inputs than this take `dense`'s plain-order weight gradient

_BIAS_PRODUCTS = contextvars.ContextVar("rewardrisk_bias_products", default=False)


@contextlib.contextmanager
def bias_gradients_as_products(enabled: bool = True):
    """While tracing inside it, `mlp` computes its layers' bias gradients as products.

    Reverse mode sums a bias's cotangent over the batch, which XLA:CPU compiles to a reduce over
    rows. Inside this, it is the product ones^T @ cotangent instead: a lone run's PPO program is a
    few per cent faster so. Under vmap that product is a batched one, which XLA:CPU computes slowly,
    and many runs lose more than one gains, so only programs that train a single run trace their
    update inside this (PPO's `flat`; docs/benchmarks.md §6). It changes what is traced, so the
    program cache's key must hold it, as it holds `flat`.
    """
    token = _BIAS_PRODUCTS.set(enabled)
    try:
        yield
    finally:
        _BIAS_PRODUCTS.reset(token)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def dense(x, w, b, narrow: bool, bias_product: bool):
    """x @ w + b, with gradients laid out for XLA:CPU; the values are the plain formula's.

    - `narrow`: reverse mode makes the weight gradient x^T @ cotangent, a product that contracts
      x's rows. XLA:CPU computes that one up to twice as slowly as a plain product when x has few
      columns (a first layer's observations). The tangent multiplies dw by a transposed copy of x
      that an optimization barrier keeps from being folded back, so that the gradient becomes
      copy @ cotangent, in the plain order.
    - `bias_product`: the bias's tangent is ones @ db, a column of ones times a row, so that its
      gradient is the product ones^T @ cotangent rather than a reduce (`bias_gradients_as_products`).

    Forward mode (TRPO's Fisher products) works as it does for any function.
    """
    return x @ w + b


def _dense_jvp(narrow, bias_product, primals, tangents):
    x, w, b = primals
    dx, dw, db = tangents
    out = x @ w + b
    terms = []  # JAX calls this with at least one tangent that is not a symbolic zero
    if not isinstance(dx, SymbolicZero):
        terms.append(dx @ w)
    if not isinstance(dw, SymbolicZero):
        if narrow:
            x_rows = jax.lax.optimization_barrier(jnp.swapaxes(x, -1, -2))
            terms.append(jnp.swapaxes(x_rows, -1, -2) @ dw)
        else:
            terms.append(x @ dw)
    if not isinstance(db, SymbolicZero):
        if bias_product:
            terms.append(jnp.ones((*out.shape[:-1], 1), out.dtype) @ db[None, :])
        else:
            terms.append(jnp.broadcast_to(db, out.shape))
    return out, sum(terms[1:], terms[0])


dense.defjvp(_dense_jvp, symbolic_zeros=True)


def mlp(layers, x, xp=jnp):
    traced = xp is jnp  # numpy (the host's one step) takes no gradients
    bias_product = traced and _BIAS_PRODUCTS.get()
    for i, layer in enumerate(layers):
        narrow = traced and x.shape[-1] < NARROW
        if narrow or bias_product:
            x = dense(x, layer["w"], layer["b"], narrow, bias_product)
        else:
            x = x @ layer["w"] + layer["b"]
        if i < len(layers) - 1:
            x = xp.tanh(x)
    return x


@dataclasses.dataclass(frozen=True)
class GaussianPolicy:
    """pi(a|s) = Normal(mlp(s), exp(log_std)^2), diagonal."""

    action_dim: int
    log_std_init: float = 0.0
    trainable_std: bool = True
    mean_bias: float = 0.0
    discrete: bool = False

    def init(self, key, obs_size):
        layers = init_mlp(key, (obs_size, *HIDDEN, self.action_dim), 0.01)
        layers[-1]["b"] = jnp.full(self.action_dim, self.mean_bias, jnp.float32)
        return {"mlp": layers, "log_std": jnp.full(self.action_dim, self.log_std_init, jnp.float32)}

    def distribution(self, params, obs, xp=jnp):
        """(mean, log_std) broadcast to the batch."""
        mean = mlp(params["mlp"], obs, xp)
        log_std = params["log_std"]
        if xp is jnp and not self.trainable_std:
            log_std = jax.lax.stop_gradient(log_std)
        return mean, xp.broadcast_to(log_std, mean.shape)

    def sample(self, key, dist):
        mean, log_std = dist
        return mean + jnp.exp(log_std) * self.noise(key, mean.shape[:-1])  # = sample_with(dist, noise(key, ...))

    def noise(self, key, batch_shape):
        """The randomness of one sample for each state of `batch_shape`: standard normals."""
        return jax.random.normal(key, (*batch_shape, self.action_dim))

    def sample_with(self, dist, noise, xp=jnp):
        """The sample `noise` (from `noise`) makes: sample(key, d) == sample_with(d, noise(key, ...))."""
        mean, log_std = dist
        return mean + xp.exp(log_std) * noise

    def mode(self, dist):
        return dist[0]

    def log_prob(self, dist, action, xp=jnp):
        mean, log_std = dist
        z = (action - mean) * xp.exp(-log_std)
        return xp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)

    def entropy(self, dist):
        return jnp.sum(dist[1] + 0.5 * math.log(2 * math.pi * math.e), axis=-1)

    def kl(self, old, new):
        """KL(old || new) per state."""
        (m0, s0), (m1, s1) = old, new
        return jnp.sum(s1 - s0 + (jnp.exp(2 * s0) + (m0 - m1) ** 2) / (2 * jnp.exp(2 * s1)) - 0.5, axis=-1)


@dataclasses.dataclass(frozen=True)
class CategoricalPolicy:
    """pi(a|s) = softmax(mlp(s))."""

    n_actions: int
    discrete: bool = True

    def init(self, key, obs_size):
        return {"mlp": init_mlp(key, (obs_size, *HIDDEN, self.n_actions), 0.01)}

    def distribution(self, params, obs, xp=jnp):
        """Log-probabilities of the actions (normalised logits)."""
        logits = mlp(params["mlp"], obs, xp)
        if xp is jnp:
            return jax.nn.log_softmax(logits)
        shifted = logits - logits.max(axis=-1, keepdims=True)  # log_softmax as jax.nn computes it
        return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))

    def sample(self, key, logits):
        return jax.random.categorical(key, logits)

    def noise(self, key, batch_shape):
        """Gumbel noise per action: jax.random.categorical is argmax(logits + gumbel(key))."""
        return jax.random.gumbel(key, (*batch_shape, self.n_actions))

    def sample_with(self, logits, noise, xp=jnp):
        return xp.argmax(logits + noise, axis=-1)

    def mode(self, logits):
        return jnp.argmax(logits, axis=-1)

    def log_prob(self, logits, action, xp=jnp):
        return xp.take_along_axis(logits, action[..., None].astype(xp.int32), axis=-1)[..., 0]

    def entropy(self, logits):
        return -jnp.sum(jnp.exp(logits) * logits, axis=-1)

    def kl(self, old, new):
        return jnp.sum(jnp.exp(old) * (old - new), axis=-1)


def init_critic(key, obs_size, n_channels):
    return init_mlp(key, (obs_size, *HIDDEN, n_channels), 1.0)


def critic(params, obs, xp=jnp):
    """[..., n_channels] value estimates."""
    return mlp(params, obs, xp)
