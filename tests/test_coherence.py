"""Coherence axioms (docs/math.md §2) as hypothesis properties, and counter-examples.

Random variables live on a fixed finite probability space: a weight vector w
(drawn once per example) and reward vectors Z, Z' over the same atoms.
"""

import jax
import numpy as np
import pytest
from hypothesis import find, given
from hypothesis import strategies as st

from rewardrisk.risk import measures as m

N = 6  # one atom count keeps the number of compiled shapes small
TOL = 1e-9

values = st.lists(st.floats(-10, 10, allow_nan=False), min_size=N, max_size=N).map(np.array)
weights = st.lists(st.floats(0.01, 1.0), min_size=N, max_size=N).map(np.array)
nonneg = st.lists(st.floats(0, 10), min_size=N, max_size=N).map(np.array)

COHERENT = {
    "mean_rmad": (lambda r, w, p: m.mean_rmad(r, w, p), st.floats(0.0, 0.5)),
    "rcvar": (lambda r, w, p: m.rcvar(r, w, p), st.floats(1e-3, 1.0)),
    "mean_sqrt_semi_volatility": (lambda r, w, p: m.mean_sqrt_semi_volatility(r, w, p), st.floats(0.0, 1.0)),
    "expected_reward": (lambda r, w, p: m.expected_reward(r, w), st.just(0.0)),
}


def eta(name, r, w, p):
    with jax.enable_x64(True):
        return float(COHERENT[name][0](r, w, p))


def measure_and_param(name):
    return st.tuples(st.just(name), COHERENT[name][1])


any_coherent = st.sampled_from(sorted(COHERENT)).flatmap(measure_and_param)


@given(any_coherent, values, nonneg, weights)
def test_monotone(np_, z, delta, w):
    name, p = np_
    assert eta(name, z + delta, w, p) >= eta(name, z, w, p) - TOL


@given(any_coherent, values, st.floats(-20, 20), weights)
def test_translation_equivariant(np_, z, c, w):
    name, p = np_
    assert abs(eta(name, z + c, w, p) - (eta(name, z, w, p) + c)) <= TOL * (1 + abs(c))


@given(any_coherent, values, st.floats(0.01, 20), weights)
def test_positively_homogeneous(np_, z, t, w):
    name, p = np_
    assert abs(eta(name, t * z, w, p) - t * eta(name, z, w, p)) <= TOL * (1 + t)


@given(any_coherent, values, values, st.floats(0, 1), weights)
def test_concave(np_, z1, z2, a, w):
    name, p = np_
    mixed = eta(name, a * z1 + (1 - a) * z2, w, p)
    assert mixed >= a * eta(name, z1, w, p) + (1 - a) * eta(name, z2, w, p) - TOL


def _mv(r, w, beta=1.0):
    with jax.enable_x64(True):
        return float(m.mean_volatility(r, w, beta))


def test_mean_volatility_not_monotone():
    z, delta, w = find(
        st.tuples(values, nonneg, weights),
        lambda x: _mv(x[0] + x[1], x[2]) < _mv(x[0], x[2]) - 1e-6,
    )
    assert np.all(delta >= 0) and _mv(z + delta, w) < _mv(z, w)


def test_mean_volatility_not_homogeneous():
    z, t, w = find(
        st.tuples(values, st.floats(0.01, 20), weights),
        lambda x: abs(_mv(x[1] * x[0], x[2]) - x[1] * _mv(x[0], x[2])) > 1e-6,
    )
    assert abs(_mv(t * z, w) - t * _mv(z, w)) > 1e-6


def test_mean_rmad_not_monotone_above_half():
    def mr(r, w):
        with jax.enable_x64(True), pytest.warns(Warning):
            return float(m.mean_rmad(r, w, 1.0))

    z, delta, w = find(
        st.tuples(values, nonneg, weights),
        lambda x: mr(x[0] + x[1], x[2]) < mr(x[0], x[2]) - 1e-6,
    )
    assert mr(z + delta, w) < mr(z, w)
