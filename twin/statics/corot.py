"""Geometrically exact energy of corotational serpentine pieces (JAX: exact gradients and Hessians).

Each beam segment's fine serpentine is cut into short pieces (``metatwin.twin.statics.pieces``). A piece's
linear condensed stiffness ``K`` (exact for small strain, from the Euler-Bernoulli frame chain) acts
on its *local* deformation: the end rotations and the chord stretch measured in a frame ``R_e``
that follows the piece (the mid rotation of its two end frames, turned so that it carries the
reference chord onto the current chord). Rigid motions of a piece cost nothing however large, so
the legs of a serpentine may twist and tilt far out of plane; only the strain inside each short
piece must stay small. That is the corotational formulation (Crisfield; Rankin and Nour-Omid)
applied to condensed superelements.

Loads are potentials, so the equilibrium is a stationary point of one total energy:

- gravity and the first-order Lorentz load are dead loads on the piece's fine vertices, which
  move as ``x_j = x_a + R_e (P_j + T_j d)`` (``P_j``: reference position relative to end a;
  ``T_j``: the condensation's interior recovery; ``d``: local deformation);
- the Lorentz load follows the wire: with constant currents the forces ``I dl x B`` of a network
  whose ports are clamped derive from ``-I B . A``, ``A = 1/2 sum x_j x x_(j+1)`` the vector area
  of the wire (the end terms cancel at every node by Kirchhoff's current law). Its part beyond
  first order in the displacements ``u_j``, ``-1/2 I B . sum u_j x u_(j+1)``, is added with the
  piece's mean field (exact for a uniform field; first-order exact for any field).

Units: mm, mN, mN mm; rotations as rotation vectors (rad) of the nodes' frames from the flat
reference, so the state is a plain vector and a flat start is ``q = 0``.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import NDArray

from metatwin.twin.statics import ckernel
from metatwin.twin.statics.pieces import LEVI_CIVITA

jax.config.update("jax_enable_x64", True)
# compiled kernels are kept between runs (a first compile of a new model shape takes seconds)
jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.expanduser("~"), ".cache", "metatwin", "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

EPS = jnp.asarray(LEVI_CIVITA)

#: the per-piece arrays the energy reads: ``metatwin.twin.statics.pieces.Pieces.data`` makes them
#: (k, chord, w0, q2, h1, h1p fixed; f_tot, f_p, f_t, b scaled by the beam current, plus gravity)


def _quat_from_rotvec(phi: Any) -> Any:
    t2 = phi @ phi
    small = t2 < 1e-8
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    s = jnp.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, jnp.sin(0.5 * t) / t)
    c = jnp.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, jnp.cos(0.5 * t))
    return jnp.concatenate([c[None], s * phi])


def _qmul(a: Any, b: Any) -> Any:
    w = a[0] * b[0] - a[1:] @ b[1:]
    v = a[0] * b[1:] + b[0] * a[1:] + jnp.cross(a[1:], b[1:])
    return jnp.concatenate([w[None], v])


def _qconj(a: Any) -> Any:
    return jnp.concatenate([a[:1], -a[1:]])


def _qmat(q: Any) -> Any:
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _rotvec_from_quat(q: Any) -> Any:
    """Rotation vector of a unit quaternion with w > 0 (a rotation below 180 degrees)."""
    w, v = q[0], q[1:]
    s2 = v @ v
    small = s2 < 1e-12 * w * w
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    r2 = s2 / (w * w)
    f = jnp.where(small, 2.0 / w * (1.0 - r2 / 3.0 + r2 * r2 / 5.0), 2.0 * jnp.arctan2(s, w) / s)
    return f * v


def _frame(qe: Any, chord: Any) -> tuple[Any, Any]:
    """Corotated frame (3x3) of a piece and its local deformation vector (12,).

    The frame is the mid rotation of the two end frames, turned by the smallest rotation that
    carries the reference chord onto the current chord; the local deformation is the end rotations
    relative to it and the chord stretch.
    """
    return _frame_v(_SELECT @ qe, chord)


#: the 9 of a piece's 12 end dofs that its frame and deformation depend on: both end rotations
#: and the relative translation (a rigid translation changes neither)
_SELECT = np.zeros((9, 12))
_SELECT[0:3, 3:6] = _SELECT[3:6, 9:12] = _SELECT[6:9, 6:9] = np.eye(3)
_SELECT[6:9, 0:3] = -np.eye(3)


def _frame_v(v: Any, chord: Any) -> tuple[Any, Any]:
    """``_frame`` of ``v = (th_a, th_b, u_b - u_a)`` (9,)."""
    qa, qb = _quat_from_rotvec(v[0:3]), _quat_from_rotvec(v[3:6])
    qm = qa + qb
    qm = qm / jnp.sqrt(qm @ qm)
    c = chord + v[6:9]
    lc = jnp.sqrt(c @ c)
    l0 = jnp.sqrt(chord @ chord)
    c0 = _qmat(qm) @ (chord / l0)
    ch = c / lc
    qal = jnp.concatenate([(1.0 + c0 @ ch)[None], jnp.cross(c0, ch)])
    qal = qal / jnp.sqrt(qal @ qal)
    qf = _qmul(qal, qm)
    rot = _qmat(qf)
    th_a = _rotvec_from_quat(_qmul(_qconj(qf), qa))
    th_b = _rotvec_from_quat(_qmul(_qconj(qf), qb))
    d = jnp.concatenate([jnp.zeros(3), th_a, (lc - l0) * chord / l0, th_b])
    return rot, d


def _z(qe: Any, chord: Any) -> Any:
    """The piece's energy variables (24,): end a's translation, the corotated frame (row-major)
    and the local deformation. The energy is a low-order polynomial in them (``_load``)."""
    rot, d = _frame(qe, chord)
    return jnp.concatenate([qe[0:3], rot.ravel(), d])


def _z21(v: Any, chord: Any) -> Any:
    rot, d = _frame_v(v, chord)
    return jnp.concatenate([rot.ravel(), d])


def _load(z: Any, p: dict[str, Any]) -> Any:
    """Load potential (mN mm) of one piece: dead loads and the follower Lorentz load, in ``z``."""
    a, rot, d = z[0:3], z[3:12].reshape(3, 3), z[12:24]
    # dead loads on the vertices x_j = x_a + R_e Q_j, Q_j = P_j + T_j d
    dead = -(p["f_tot"] @ a) - jnp.sum(rot * (p["f_p"] + p["f_t"] @ d))
    # Lorentz load beyond first order: -1/2 b . sum_j u_j x u_(j+1), u_j = a + R_e Q_j - P_j
    b = p["b"]
    v_n = rot @ (p["chord"] + d[6:9]) - p["chord"]
    w = p["w0"] + (p["h1"] + p["h1p"]) @ d  # sum_j Q_j (x) Q_(j+1) to first order in d
    s_qq = jnp.einsum("rkl,kl->r", EPS, w) + (p["q2"] @ d) @ d
    g = p["w0"] + p["h1"] @ d  # sum_j Q_j (x) P_(j+1)
    gp = p["w0"] + p["h1p"] @ d  # sum_j P_j (x) Q_(j+1)
    bs = (
        b @ jnp.cross(a, v_n)
        + (rot.T @ b) @ s_qq
        - jnp.einsum("rkl,r,km,ml->", EPS, b, rot, g)
        - jnp.einsum("rkl,r,lm,km->", EPS, b, rot, gp)
        + b @ jnp.einsum("rkl,kl->r", EPS, p["w0"])
    )
    return dead - 0.5 * bs


def _load_hessian(z: Any, p: dict[str, Any]) -> Any:
    """The Hessian (24, 24) of ``_load`` in ``z``, written out: the load is linear in ``a`` and
    in the frame, so only the mixed blocks and the ``d d`` block of the vector area are nonzero
    (``tests/test_twin_corot.py`` checks it against automatic differentiation)."""
    a, rot, d = z[0:3], z[3:12].reshape(3, 3), z[12:24]
    b = p["b"]
    e_b = jnp.einsum("rkl,r->kl", EPS, b)  # E_kl = eps_rkl b_r
    cd = p["chord"] + d[6:9]
    # -1/2 b . (a x v_n), v_n = R (c + d_t) - c
    h_ar = -0.5 * jnp.einsum("st,m->stm", e_b, cd).reshape(3, 9)
    h_ad = jnp.zeros((3, 12)).at[:, 6:9].set(-0.5 * e_b @ rot)
    h_rd = jnp.zeros((3, 3, 12)).at[:, :, 6:9].set(-0.5 * jnp.einsum("s,st,mn->tmn", a, e_b, jnp.eye(3)))
    # dead loads
    h_rd = h_rd - p["f_t"]
    # -1/2 (R' b) . s_qq(d)
    q2s = p["q2"] + jnp.swapaxes(p["q2"], 1, 2)
    s_d = jnp.einsum("mkl,kln->mn", EPS, p["h1"] + p["h1p"]) + q2s @ d  # (3, 12)
    h_rd = h_rd - 0.5 * jnp.einsum("k,mn->kmn", b, s_d)
    h_dd = -0.5 * jnp.einsum("m,mij->ij", rot.T @ b, q2s)
    # +1/2 eps b R g and +1/2 eps b R gp
    h_rd = h_rd + 0.5 * jnp.einsum("kl,mln->kmn", e_b, p["h1"])
    h_rd = h_rd + 0.5 * jnp.einsum("kl,kmn->lmn", e_b, p["h1p"])
    h_rd = h_rd.reshape(9, 12)
    h = jnp.zeros((24, 24))
    h = h.at[0:3, 3:12].set(h_ar).at[3:12, 0:3].set(h_ar.T)
    h = h.at[0:3, 12:24].set(h_ad).at[12:24, 0:3].set(h_ad.T)
    h = h.at[3:12, 12:24].set(h_rd).at[12:24, 3:12].set(h_rd.T)
    return h.at[12:24, 12:24].set(h_dd)


def piece_energy(qe: Any, p: dict[str, Any]) -> Any:
    """Total potential (mN mm) of one piece for its end dofs ``qe`` (12,) and data ``p``."""
    z = _z(qe, p["chord"])
    d = z[12:24]
    return 0.5 * d @ (p["k"] @ d) + _load(z, p)


def _piece_terms(qe: Any, sig: Any, p: dict[str, Any]) -> tuple[Any, Any, Any, Any, Any]:
    """Energy, gradient, tangent, local deformation ``d`` and its Jacobian of one piece.

    The tangent is the Hessian by the chain rule through ``z``: ``Jz' (H_load + K) Jz +
    sum_k w_k grad^2 z_k`` with ``w`` the energy's gradient in ``z``, except that the strain part
    of ``w`` is the stress ``sig`` (12,) passed in rather than ``K d``: with ``sig = K d`` it is the
    exact Hessian; with the stress extrapolated linearly from the last Newton step it is the
    mixed-integration-point tangent (Magisano, Leonetti and Garcea 2017), whose Newton steps do not
    mistake the second-order stretch of a stiff piece turned by the previous step for a real load.
    """
    sel = jnp.asarray(_SELECT)
    v = sel @ qe
    z21 = _z21(v, p["chord"])
    z = jnp.concatenate([qe[0:3], z21])
    jz = jnp.concatenate([jnp.eye(3, 12), jax.jacfwd(_z21)(v, p["chord"]) @ sel])
    d = z[12:24]
    kd = p["k"] @ d
    load, g_load = jax.value_and_grad(_load)(z, p)
    energy = 0.5 * d @ kd + load
    grad = jz.T @ (g_load + jnp.concatenate([jnp.zeros(12), kd]))
    h_z = _load_hessian(z, p).at[12:24, 12:24].add(p["k"])
    w = g_load[3:24] + jnp.concatenate([jnp.zeros(9), sig])
    hess = jz.T @ h_z @ jz + sel.T @ jax.hessian(lambda u: w @ _z21(u, p["chord"]))(v) @ sel
    return energy, grad, hess, d, jz[12:24]


def local_frames(qe: Any, chord: Any) -> tuple[Any, Any]:
    """Frames (H, 3, 3) and local deformations (H, 12) of all pieces (for recovering vertices)."""
    return jax.vmap(_frame)(qe, chord)


_energy_all = jax.jit(jax.vmap(piece_energy))
_terms_all = jax.jit(jax.vmap(_piece_terms))
_exact_all = jax.jit(jax.vmap(lambda qe, p: _piece_terms(qe, p["k"] @ _frame(qe, p["chord"])[1], p)[:3]))
_grad_all = jax.jit(jax.vmap(jax.grad(piece_energy)))
_frames_all = jax.jit(local_frames)


# ---------------------------------------------------------------------------------------------
# the batched functions: compiled C kernels of the per-piece functions above where a C compiler
# is found (``metatwin.twin.statics.ckernel``: generated from this JAX code, several times faster than XLA),
# else JAX itself (``METATWIN_KERNEL=jax`` forces JAX)

F64 = NDArray[np.float64]
_KEY_TEXT = "".join(open(f).read() for f in (__file__, ckernel.__file__))
_KERNELS: dict[str, ckernel.Kernel | None] = {}
_PACKED: list[tuple[dict[str, F64], F64]] = []


def _kernel(name: str, fn: Any, example: tuple[Any, ...]) -> ckernel.Kernel | None:
    if name not in _KERNELS:
        _KERNELS[name] = ckernel.compile_piecewise(name, fn, example, _KEY_TEXT)
    return _KERNELS[name]


def _packed(data: dict[str, F64]) -> F64:
    """The per-piece data flattened in ``jax.tree`` order (sorted keys), (H, n); the last few are
    kept, by the identity of their dict (a solve's data is made once and never changed)."""
    for d, arr in _PACKED:
        if d is data:
            return arr
    h = len(data["chord"])
    arr = np.ascontiguousarray(np.concatenate([np.asarray(data[k]).reshape(h, -1) for k in sorted(data)], axis=1))
    _PACKED.insert(0, (data, arr))
    del _PACKED[4:]
    return arr


def _split(y: F64, shapes: tuple[tuple[int, ...], ...]) -> tuple[F64, ...]:
    out, at = [], 0
    for shape in shapes:
        n = int(np.prod(shape))
        out.append(y[:, at:at + n].reshape((len(y), *shape)))
        at += n
    return tuple(out)


def kernel_kind() -> str:
    """``c`` where the compiled kernels are in use, ``jax`` where JAX computes the pieces."""
    return "c" if _kernel("corot_energy", piece_energy, (np.zeros(12), _EXAMPLE)) is not None else "jax"


#: per-piece data of the right shapes (the kernels do not depend on the values)
_EXAMPLE = {"k": np.eye(12), "chord": np.ones(3), "w0": np.zeros((3, 3)), "q2": np.zeros((3, 12, 12)),
            "h1": np.zeros((3, 3, 12)), "h1p": np.zeros((3, 3, 12)), "f_tot": np.zeros(3), "f_p": np.zeros((3, 3)),
            "f_t": np.zeros((3, 3, 12)), "b": np.zeros(3)}


def _compiled(name: str, fn: Any, example: tuple[Any, ...], data: dict[str, F64]) -> ckernel.Kernel | None:
    """The kernel where it exists and ``data`` has the shapes it was made for."""
    if set(data) != set(_EXAMPLE) or any(np.shape(data[k])[1:] != np.shape(v) for k, v in _EXAMPLE.items()):
        return None
    return _kernel(name, fn, example)


_Z12 = np.zeros(12)


def energies(qe: F64, data: dict[str, F64]) -> F64:
    """(H,) piece energies for end dofs ``qe`` (H, 12)."""
    k = _compiled("corot_energy", piece_energy, (_Z12, _EXAMPLE), data)
    if k is None:
        return np.asarray(_energy_all(qe, data))
    return k(qe, _packed(data))[:, 0]


def gradients(qe: F64, data: dict[str, F64]) -> F64:
    """(H, 12) piece energy gradients in their end dofs."""
    k = _compiled("corot_gradient", jax.grad(piece_energy), (_Z12, _EXAMPLE), data)
    if k is None:
        return np.asarray(_grad_all(qe, data))
    return k(qe, _packed(data))


def terms(qe: F64, data: dict[str, F64]) -> tuple[F64, F64, F64]:
    """Energies (H,), gradients (H, 12) and exact Hessians (H, 12, 12) of all pieces."""
    k = _compiled("corot_mixed", _piece_terms, (_Z12, _Z12, _EXAMPLE), data)
    if k is None:
        e, g, h = _exact_all(qe, data)
        return np.asarray(e), np.asarray(g), np.asarray(h)
    sig = np.einsum("hij,hj->hi", data["k"], frames(qe, data["chord"])[1])  # the state's own stresses
    e, g, h, _, _ = _split(k(qe, sig, _packed(data)), ((), (12,), (12, 12), (12,), (12, 12)))
    return e, g, h


def mixed_terms(qe: F64, sig: F64, data: dict[str, F64]) -> tuple[F64, ...]:
    """Energies (H,), gradients (H, 12), mixed tangents (H, 12, 12) for the piece stresses ``sig``
    (H, 12), local deformations (H, 12) and their Jacobians (H, 12, 12): see ``_piece_terms``."""
    k = _compiled("corot_mixed", _piece_terms, (_Z12, _Z12, _EXAMPLE), data)
    if k is None:
        return tuple(np.asarray(x) for x in _terms_all(qe, sig, data))
    return _split(k(qe, sig, _packed(data)), ((), (12,), (12, 12), (12,), (12, 12)))


def frames(qe: F64, chord: F64) -> tuple[F64, F64]:
    """Corotated frames (H, 3, 3) and local deformations (H, 12) of all pieces."""
    k = _kernel("corot_frames", _frame, (_Z12, np.ones(3))) if np.shape(chord)[1:] == (3,) else None
    if k is None:
        rot, d = _frames_all(qe, chord)
        return np.asarray(rot), np.asarray(d)
    rot, d = _split(k(qe, chord), ((3, 3), (12,)))
    return rot, d


def jax_reference() -> dict[str, Any]:
    """The JAX versions of the batched functions, for checking the compiled kernels."""
    return {"energies": lambda qe, data: np.asarray(_energy_all(qe, data)),
            "gradients": lambda qe, data: np.asarray(_grad_all(qe, data)),
            "terms": lambda qe, data: tuple(np.asarray(x) for x in _exact_all(qe, data)),
            "mixed_terms": lambda qe, sig, data: tuple(np.asarray(x) for x in _terms_all(qe, sig, data)),
            "frames": lambda qe, chord: tuple(np.asarray(x) for x in _frames_all(qe, chord))}
