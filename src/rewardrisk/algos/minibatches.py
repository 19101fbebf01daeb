"""Epochs of shuffled, fixed-size minibatches (jit needs fixed shapes).

A batch that `size` does not divide leaves a different remainder out of each
epoch, since every epoch reshuffles.
"""

import jax


def minibatch_epochs(step, carry, key, n: int, size: int, n_epochs: int):
    """Scan `step(carry, indices) -> (carry, out)` over n_epochs x (n // size) minibatches."""
    size = min(size, n)
    n_minibatches = n // size

    def epoch(carry, key):
        order = jax.random.permutation(key, n)[: n_minibatches * size].reshape(n_minibatches, size)
        return jax.lax.scan(step, carry, order)

    return jax.lax.scan(epoch, carry, jax.random.split(key, n_epochs))
