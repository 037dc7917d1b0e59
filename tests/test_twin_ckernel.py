"""The compiled C kernels (``metatwin.twin.statics.ckernel``) against the JAX functions they are made from.

The generator evaluates a jaxpr on symbolic scalars and writes C; every primitive rule it has is
exercised by a small function here, and the corotational energy's kernels must equal JAX's to
round-off on random states (large rotations included). Where a C compiler is on the PATH the
kernels must build: a generator that breaks does not pass by falling back to JAX.
"""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from metatwin.core.samples import get_sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics import ckernel, corot
from metatwin.twin.statics.corot_solver import build_corot

HAVE_CC = ckernel._compiler() is not None


def _small(x, p):
    """Exercises the evaluator's rules: select_n, comparisons, atan2, sqrt/sin/cos, integer_pow,
    dot_general with batch and contracting dims, reduce_sum, scatter and scatter-add, slicing,
    concatenation, broadcasting, a nested jit, a non-finite constant."""
    m = x[:6].reshape(2, 3)
    r = jnp.where(x[0] < 0.3, jnp.sin(x[1]) * x[2] ** 3, jnp.cos(x[1]) / (1.0 + x[2] ** 2))
    a = jnp.arctan2(x[3], x[4] + 2.0) + jnp.sqrt(1.0 + x[5] ** 2)
    bat = jnp.einsum("bij,bj->bi", p["t"], jnp.stack([x[:3], x[3:6]]))
    out = jnp.zeros((3, 3)).at[0, :].set(x[:3]).at[1:, 1:].add(p["t"][0, :2, :2] * x[6])
    inner = jax.jit(lambda u: jnp.concatenate([u, u[::-1] * 2.0]))(x[6:8])
    grad = jax.grad(lambda u: jnp.sum(u**2 * jnp.sin(u)))(x)
    far = jnp.where(x[7] > 50.0, jnp.inf, x[7])  # an infinite constant in the C source
    return r + a, bat, out, m.sum(axis=1), inner, grad, far


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler on the PATH: the JAX functions are used")
def test_generator_rules_reproduce_jax_on_a_small_function(tmp_path, monkeypatch):
    monkeypatch.setenv("METATWIN_CACHE", str(tmp_path))
    rng = np.random.default_rng(0)
    p = {"t": rng.normal(size=(2, 3, 3))}
    k = ckernel.compile_piecewise("small", _small, (np.zeros(8), p), "test")
    assert k is not None
    xs = rng.normal(size=(50, 8))
    xs[::2, 0] = 0.1  # both branches of the select
    ps = {"t": rng.normal(size=(50, 2, 3, 3))}
    got = k(xs, ps["t"].reshape(50, -1))
    want = jax.vmap(lambda x, t: jnp.concatenate([jnp.ravel(o) for o in _small(x, {"t": t})]))(xs, ps["t"])
    assert got.shape == want.shape
    assert np.abs(got - np.asarray(want)).max() < 1e-12 * np.abs(np.asarray(want)).max()
    # cached: a second call loads the library instead of generating it
    assert ckernel.compile_piecewise("small", _small, (np.zeros(8), p), "test").library == k.library
    # the pieces of a block (ckernel.WIDTH lanes) do not interact: any order, and any count (a
    # last block that is not full repeats its last piece), gives every piece the same bits
    order = rng.permutation(50)
    assert np.array_equal(k(xs[order], ps["t"][order].reshape(50, -1)), got[order])
    for n in (1, ckernel.WIDTH - 1, ckernel.WIDTH + 1, 2 * ckernel.WIDTH):
        assert np.array_equal(k(xs[7:7 + n], ps["t"][7:7 + n].reshape(n, -1)), got[7:7 + n]), n


def test_kernels_are_off_when_asked_or_without_a_compiler(monkeypatch):
    monkeypatch.setenv("METATWIN_KERNEL", "jax")
    assert ckernel.compile_piecewise("never", _small, (np.zeros(8), {"t": np.zeros((2, 3, 3))}), "x") is None
    monkeypatch.delenv("METATWIN_KERNEL")
    monkeypatch.setattr(shutil, "which", lambda name: None)
    monkeypatch.delenv("CC", raising=False)
    assert ckernel.compile_piecewise("never", _small, (np.zeros(8), {"t": np.zeros((2, 3, 3))}), "x") is None


def test_corotational_kernels_equal_the_jax_reference():
    """Energies, gradients, exact and mixed Hessians, deformations, Jacobians and frames of a
    2x2 model's pieces at rotations of ~0.5 rad, with C (where a compiler exists) and JAX."""
    assert corot.kernel_kind() == ("c" if HAVE_CC else "jax")
    s = get_sample("2x2-nonlinear")
    red = build_corot(s, FieldSpec())
    rng = np.random.default_rng(5)
    data = red.pieces.data(rng.uniform(-25, 25, len(s.beams)))
    qe = rng.normal(size=(len(red.pieces.pieces), 12)) * 0.5
    qe[:7] = 0.0  # the small-angle branches of the rotation maps
    sig = rng.normal(size=qe.shape)
    ref = corot.jax_reference()
    cases = {"energies": (qe, data), "gradients": (qe, data), "terms": (qe, data), "mixed_terms": (qe, sig, data),
             "frames": (qe, data["chord"])}
    for name, args in cases.items():
        got, want = getattr(corot, name)(*args), ref[name](*args)
        got, want = (got, want) if isinstance(got, tuple) else ((got,), (want,))
        for a, b in zip(got, want, strict=True):
            assert a.shape == b.shape, name
            assert np.abs(a - b).max() <= 1e-12 * max(np.abs(b).max(), 1e-12), name


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler on the PATH: the JAX functions are used")
def test_kernels_give_the_same_bits_at_every_vector_width(tmp_path, monkeypatch):
    """Contraction is off, so 2 lanes (SSE2, the width without AVX2) and 4 (AVX2) round alike."""
    monkeypatch.setenv("METATWIN_CACHE", str(tmp_path))
    rng = np.random.default_rng(1)
    p = {"t": rng.normal(size=(2, 3, 3))}
    xs, ts = rng.normal(size=(9, 8)), rng.normal(size=(9, 2 * 3 * 3))
    outs = []
    for width in (2, 4):
        monkeypatch.setattr(ckernel, "WIDTH", width)
        k = ckernel.compile_piecewise("small", _small, (np.zeros(8), p), "test")
        assert k is not None
        outs.append(k(xs, ts))
    assert outs[0].shape == outs[1].shape and np.array_equal(outs[0], outs[1])
