"""Compile a JAX per-piece function into straight-line C, looped over the pieces with OpenMP.

The corotational energy's derivatives (``metatwin.twin.statics.corot``) are written once, in JAX, and JAX
differentiates them. Batched over ~1200 small pieces, XLA's CPU code runs them at well under a
Gflop/s. This module traces the *unbatched* function to a jaxpr, evaluates the jaxpr on symbolic
scalars (every array element one node of an expression graph, hash-consed so that equal
subexpressions are one node, constants folded so that the zeros and ones of forward-mode
derivatives prune themselves away), and writes the graph as one C function of vector
statements (GCC's vector extension, which clang reads too): each computes one scalar of the
graph for WIDTH pieces at once (4 with AVX2, else 2), one piece a lane, and OpenMP loops over
the blocks of pieces; the lanes round as scalar code would, so the width changes no bit. A
C compiler turns it into code several times faster than XLA's (compare ``METATWIN_KERNEL=jax
metatwin bench twin`` with ``metatwin bench twin``). The C is generated
from the JAX reference each time the reference changes (the cache key hashes the source), so
there is no second implementation to keep in step; ``tests/test_twin_corot.py`` checks the
compiled kernels against JAX.

Where no C compiler is found (or ``METATWIN_KERNEL=jax``), :func:`compile_piecewise` returns
None and the caller uses JAX. The compiled library lives in ``~/.cache/metatwin/kernels``
(``METATWIN_CACHE`` overrides the folder).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore
from numpy.typing import NDArray

# ---------------------------------------------------------------------------------------------
# symbolic scalars


class _Node:
    """One scalar of the expression graph: an operation on earlier nodes, a constant or an input."""

    __slots__ = ("args", "id", "op", "val")

    def __init__(self, op: str, args: tuple[_Node, ...], val: Any, ident: int):
        self.op, self.args, self.val, self.id = op, args, val, ident


_MATH: dict[str, Callable[..., float]] = {"sqrt": math.sqrt, "sin": math.sin, "cos": math.cos, "atan2": math.atan2}


class _Graph:
    """The hash-consed graph with constant folding and the algebraic identities that prune the
    zeros and ones of forward-mode derivatives (x*0, x*1, x+0, -(-x))."""

    def __init__(self) -> None:
        self.table: dict[tuple[Any, ...], _Node] = {}
        self.nodes: list[_Node] = []
        self.zero, self.one = self.const(0.0), self.const(1.0)

    def node(self, op: str, *args: _Node, val: Any = None) -> _Node:
        key = (op, tuple(a.id for a in args), val)
        n = self.table.get(key)
        if n is None:
            n = _Node(op, args, val, len(self.nodes))
            self.table[key] = n
            self.nodes.append(n)
        return n

    def const(self, x: float) -> _Node:
        x = float(x)
        return self.node("c", val=0.0 if x == 0.0 else x)

    @staticmethod
    def is_const(n: _Node, v: float | None = None) -> bool:
        return n.op == "c" and (v is None or n.val == v)

    def add(self, a: _Node, b: _Node) -> _Node:
        if self.is_const(a) and self.is_const(b):
            return self.const(a.val + b.val)
        if self.is_const(a, 0.0):
            return b
        if self.is_const(b, 0.0):
            return a
        if b.op == "neg":
            return self.sub(a, b.args[0])
        if a.op == "neg":
            return self.sub(b, a.args[0])
        return self.node("+", *sorted((a, b), key=lambda n: n.id))

    def sub(self, a: _Node, b: _Node) -> _Node:
        if self.is_const(a) and self.is_const(b):
            return self.const(a.val - b.val)
        if self.is_const(b, 0.0):
            return a
        if self.is_const(a, 0.0):
            return self.neg(b)
        if a is b:
            return self.zero
        if b.op == "neg":
            return self.add(a, b.args[0])
        return self.node("-", a, b)

    def neg(self, a: _Node) -> _Node:
        if self.is_const(a):
            return self.const(-a.val)
        if a.op == "neg":
            return a.args[0]
        return self.node("neg", a)

    def mul(self, a: _Node, b: _Node) -> _Node:
        if self.is_const(a) and self.is_const(b):
            return self.const(a.val * b.val)
        if self.is_const(a, 0.0) or self.is_const(b, 0.0):
            return self.zero
        for x, y in ((a, b), (b, a)):
            if self.is_const(x, 1.0):
                return y
            if self.is_const(x, -1.0):
                return self.neg(y)
        return self.node("*", *sorted((a, b), key=lambda n: n.id))

    def div(self, a: _Node, b: _Node) -> _Node:
        if self.is_const(a) and self.is_const(b):
            return self.const(a.val / b.val)
        if self.is_const(a, 0.0):
            return self.zero
        if self.is_const(b, 1.0):
            return a
        return self.node("/", a, b)

    def call(self, name: str, *a: _Node) -> _Node:
        if all(self.is_const(x) for x in a):
            return self.const(_MATH[name](*[x.val for x in a]))
        return self.node(name, *a)

    def compare(self, op: str, a: _Node, b: _Node) -> _Node:
        if self.is_const(a) and self.is_const(b):
            return self.const(float({"<": a.val < b.val, "==": a.val == b.val, ">": a.val > b.val}[op]))
        return self.node(op, a, b)

    def select(self, p: _Node, false: _Node, true: _Node) -> _Node:
        if self.is_const(p):
            return true if p.val else false
        if false is true:
            return false
        return self.node("sel", p, false, true)


# ---------------------------------------------------------------------------------------------
# the jaxpr evaluator

#: data-movement primitives: every output element is an input element (or a constant)
_STRUCTURAL = {"broadcast_in_dim", "reshape", "slice", "squeeze", "transpose", "concatenate", "stack", "pad", "split",
               "rev", "expand_dims", "copy", "copy_p", "scatter", "gather", "dynamic_slice", "dynamic_update_slice"}


class _Evaluator:
    """Evaluates a jaxpr on numpy object arrays of graph nodes (numeric arrays where constant)."""

    def __init__(self, graph: _Graph):
        self.g = graph
        g = graph
        self.elementwise: dict[str, Any] = {
            "mul": np.frompyfunc(g.mul, 2, 1), "add": np.frompyfunc(g.add, 2, 1),
            "add_any": np.frompyfunc(g.add, 2, 1), "sub": np.frompyfunc(g.sub, 2, 1),
            "div": np.frompyfunc(g.div, 2, 1), "atan2": np.frompyfunc(lambda a, b: g.call("atan2", a, b), 2, 1),
            "lt": np.frompyfunc(lambda a, b: g.compare("<", a, b), 2, 1),
            "gt": np.frompyfunc(lambda a, b: g.compare(">", a, b), 2, 1),
            "eq": np.frompyfunc(lambda a, b: g.compare("==", a, b), 2, 1),
        }
        self.unary: dict[str, Any] = {
            "neg": np.frompyfunc(g.neg, 1, 1), "square": np.frompyfunc(lambda a: g.mul(a, a), 1, 1),
            **{f: np.frompyfunc(lambda a, f=f: g.call(f, a), 1, 1) for f in ("sqrt", "sin", "cos")},
        }
        self.select = np.frompyfunc(g.select, 3, 1)

    def obj(self, a: Any) -> NDArray[Any]:
        a = np.asarray(a)
        if a.dtype == object:
            return a
        out = np.empty(a.shape, dtype=object)
        for i, x in np.ndenumerate(a):
            out[i] = self.g.const(float(x))
        return out

    @staticmethod
    def _symbolic(v: Any) -> bool:
        return isinstance(v, np.ndarray) and v.dtype == object

    def structural(self, eqn: Any, vals: list[Any]) -> list[NDArray[Any]]:
        """A data-movement primitive, applied by JAX itself to arrays of element ids."""
        pool: list[_Node] = []
        ids = []
        for v in vals:
            a = np.asarray(v)
            if a.dtype != object and not np.issubdtype(a.dtype, np.floating):  # integer indices
                ids.append(a)
                continue
            a = self.obj(a)
            ida = np.arange(len(pool), len(pool) + a.size, dtype=np.float64).reshape(a.shape)
            pool.extend(a.ravel().tolist())
            ids.append(ida)
        out = eqn.primitive.bind(*[jnp.asarray(x) for x in ids], **eqn.params)
        res = []
        for o in out if eqn.primitive.multiple_results else [out]:
            o = np.asarray(o)
            r = np.empty(o.shape, dtype=object)
            for i, x in np.ndenumerate(o):
                r[i] = pool[int(x)]
            res.append(r)
        return res

    def scatter_add(self, eqn: Any, vals: list[Any]) -> NDArray[Any]:
        from jax._src.lax import slicing

        op, idx, upd = self.obj(vals[0]), np.asarray(vals[1]), self.obj(vals[2])
        uid = np.arange(1, upd.size + 1, dtype=np.float64).reshape(upd.shape)  # 0: no update (add or set alike)
        placed = np.asarray(slicing.scatter_p.bind(jnp.zeros(op.shape), jnp.asarray(idx), jnp.asarray(uid),
                                                   **eqn.params))
        out = op.copy()
        flat = upd.ravel()
        for i, x in np.ndenumerate(placed):
            if x > 0:
                out[i] = self.g.add(op[i], flat[int(x) - 1])  # type: ignore[arg-type]
        return out

    def dot_general(self, a: Any, b: Any, params: dict[str, Any]) -> NDArray[Any]:
        (ca, cb), (ba, bb) = params["dimension_numbers"]
        a, b = self.obj(a), self.obj(b)
        fa = [i for i in range(a.ndim) if i not in ca and i not in ba]
        fb = [i for i in range(b.ndim) if i not in cb and i not in bb]
        nb = math.prod(a.shape[i] for i in ba)
        nk = math.prod(a.shape[i] for i in ca)
        sfa, sfb = [a.shape[i] for i in fa], [b.shape[i] for i in fb]
        am = np.transpose(a, [*ba, *fa, *ca]).reshape(nb, math.prod(sfa), nk)
        bm = np.transpose(b, [*bb, *fb, *cb]).reshape(nb, math.prod(sfb), nk)
        out = np.empty((nb, am.shape[1], bm.shape[1]), dtype=object)
        g = self.g
        for n in range(nb):
            for i in range(am.shape[1]):
                for j in range(bm.shape[1]):
                    acc = g.zero
                    for k in range(nk):
                        acc = g.add(acc, g.mul(am[n, i, k], bm[n, j, k]))
                    out[n, i, j] = acc
        return out.reshape([a.shape[i] for i in ba] + sfa + sfb)

    def reduce_sum(self, a: Any, axes: Sequence[int]) -> NDArray[Any]:
        a = self.obj(a)
        keep = [i for i in range(a.ndim) if i not in axes]
        shape = [a.shape[i] for i in keep]
        t = np.transpose(a, keep + sorted(axes)).reshape(math.prod(shape), -1)
        out = np.empty(t.shape[0], dtype=object)
        for i in range(t.shape[0]):
            acc = self.g.zero
            for x in t[i]:
                acc = self.g.add(acc, x)
            out[i] = acc
        return out.reshape(shape)

    def integer_pow(self, a: Any, y: int) -> NDArray[Any]:
        g = self.g

        def power(t: _Node) -> _Node:
            r = g.one
            for _ in range(abs(y)):
                r = g.mul(r, t)
            return g.div(g.one, r) if y < 0 else r

        return np.asarray(np.frompyfunc(power, 1, 1)(self.obj(a)), dtype=object)

    def run(self, jaxpr: Any, consts: Sequence[Any], args: Sequence[Any]) -> list[Any]:
        env: dict[Any, Any] = {}

        def read(v: Any) -> Any:
            return np.asarray(v.val) if isinstance(v, jcore.Literal) else env[v]

        for v, c in zip(jaxpr.constvars, consts, strict=True):
            env[v] = np.asarray(c)
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            vals = [read(v) for v in eqn.invars]
            name = eqn.primitive.name
            outs: list[Any]
            if name in ("jit", "pjit"):
                inner = eqn.params["jaxpr"]
                outs = self.run(inner.jaxpr, inner.consts, vals)
            elif not any(self._symbolic(v) for v in vals):  # constant: JAX computes it
                out = eqn.primitive.bind(*[jnp.asarray(v) for v in vals], **eqn.params)
                outs = [np.asarray(o) for o in (out if eqn.primitive.multiple_results else [out])]
            elif name in self.elementwise:
                a, b = np.broadcast_arrays(self.obj(vals[0]), self.obj(vals[1]))
                outs = [np.asarray(self.elementwise[name](a, b), dtype=object)]
            elif name in self.unary:
                outs = [np.asarray(self.unary[name](self.obj(vals[0])), dtype=object)]
            elif name == "integer_pow":
                outs = [self.integer_pow(vals[0], eqn.params["y"])]
            elif name == "select_n":
                if len(vals) != 3:
                    raise NotImplementedError("select_n with more than two cases")
                p, f, t = np.broadcast_arrays(*(self.obj(v) for v in vals))
                outs = [np.asarray(self.select(p, f, t), dtype=object)]
            elif name == "dot_general":
                outs = [self.dot_general(vals[0], vals[1], eqn.params)]
            elif name == "reduce_sum":
                outs = [self.reduce_sum(vals[0], eqn.params["axes"])]
            elif name == "convert_element_type":
                outs = [self.obj(vals[0])]
            elif name == "scatter-add":
                outs = [self.scatter_add(eqn, vals)]
            elif name in _STRUCTURAL:
                outs = self.structural(eqn, vals)
            else:
                raise NotImplementedError(f"ckernel: no symbolic rule for the primitive {name!r}")
            for v, o in zip(eqn.outvars, outs, strict=True):
                env[v] = o
        return [read(v) for v in jaxpr.outvars]


# ---------------------------------------------------------------------------------------------
# C source


@functools.cache
def _isa_flags() -> tuple[str, ...]:
    """``-mavx2`` where this CPU has AVX2 (Linux x86-64), else nothing."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split() for line in f if line.startswith("flags")), [])
    except OSError:
        return ()
    return ("-mavx2",) if "avx2" in flags else ()


#: pieces one call of the generated function computes, one per lane of GCC's vector extension
#: (``vector_size``): every scalar statement becomes one vector statement, so the lanes run the
#: same operations in the same order as scalar code would, and with contraction off
#: (``-ffp-contract=off``: no fused multiply-adds) the answers do not depend on the width or the
#: instruction set. 4 doubles (one 256-bit register) with AVX2; else 2 (SSE2's 128 bits, which
#: every x86-64 has: 4 lanes split into pairs took 125 s to compile against 38 s with AVX2)
WIDTH = 4 if _isa_flags() else 2


def _c_source(graph: _Graph, outputs: list[_Node], name: str, n_in: Sequence[int], width: int) -> str:
    """One C function of the graph on ``width`` pieces at once (inputs: one vector per value of the
    argument groups, ``n_in`` values each; outputs ``y``) and the loop over blocks of pieces."""
    seen: set[int] = set()
    stack = list(outputs)
    while stack:
        n = stack.pop()
        if n.id not in seen:
            seen.add(n.id)
            stack.extend(n.args)
    offsets = [sum(n_in[:k]) for k in range(len(n_in))]

    def ref(n: _Node, vector: bool = False) -> str:
        """A node as an operand (``vector``: a constant broadcast, where no scalar may stand)."""
        if n.op == "c":
            if not math.isfinite(n.val):
                lit = "NAN" if math.isnan(n.val) else ("INFINITY" if n.val > 0 else "(-INFINITY)")
            else:
                lit = f"({n.val!r})"
            return f"((V){{}} + {lit})" if vector else lit
        if n.op == "in":
            group, index = n.val
            return f"xb[{offsets[group] + index}]"
        return f"t{n.id}"

    binary = {"+": "+", "-": "-", "*": "*", "/": "/"}
    lines = []
    for i in sorted(seen):  # ids are a topological order: arguments are made first
        n = graph.nodes[i]
        if n.op in ("c", "in"):
            continue
        if n.op in ("<", ">", "=="):  # a lane mask (-1 or 0), only ever the predicate of a select
            lines.append(f"  const VL t{n.id} = {ref(n.args[0], True)} {n.op} {ref(n.args[1], True)};")
            continue
        if n.op == "sel":
            p, false, true = n.args
            mask = ref(p) if p.op in ("<", ">", "==") else f"({ref(p, True)} != 0.0)"
            e = f"vsel({mask}, {ref(false, True)}, {ref(true, True)})"
        elif n.op in binary:  # (constant folding leaves a vector on at least one side)
            e = f"{ref(n.args[0])} {binary[n.op]} {ref(n.args[1])}"
        elif n.op == "neg":
            e = f"-{ref(n.args[0])}"
        else:
            e = f"v{n.op}({', '.join(ref(x, True) for x in n.args)})"
        lines.append(f"  const V t{n.id} = {e};")
    lines += [f"  yb[{j}] = {ref(n, True)};" for j, n in enumerate(outputs)]
    w, n_all, n_out = width, sum(n_in), len(outputs)
    lanes = f"for (int l = 0; l < {w}; ++l)"
    math1 = "".join(f"static inline V v{f}(V a) {{ V r; {lanes} r[l] = {f}(a[l]); return r; }}\n"
                    for f in ("sqrt", "sin", "cos"))
    loop_args = ", ".join(f"const double* x{k}, long s{k}" for k in range(len(n_in)))
    gather = "".join(
        f"    for (long j = 0; j < {n_in[k]}; ++j) {lanes} xb[{offsets[k]} + j][l] = x{k}[p[l] * s{k} + j];\n"
        for k in range(len(n_in)))
    return (
        "#include <math.h>\n"
        f"typedef double V __attribute__((vector_size({8 * w})));\n"
        f"typedef long long VL __attribute__((vector_size({8 * w})));\n"
        "static inline V vsel(VL m, V f, V t) { return (V)(((VL)t & m) | ((VL)f & ~m)); }\n"
        + math1
        + f"static inline V vatan2(V a, V b) {{ V r; {lanes} r[l] = atan2(a[l], b[l]); return r; }}\n"
        f"static void {name}_block(const V* restrict xb, V* restrict yb) {{\n" + "\n".join(lines) + "\n}\n"
        f"void {name}(long n, {loop_args}, double* y, long sy) {{\n"
        "  #pragma omp parallel for schedule(static)\n"
        f"  for (long b = 0; b < (n + {w - 1}) / {w}; ++b) {{\n"
        f"    V xb[{n_all}], yb[{n_out}];\n"
        f"    long p[{w}];  /* the block's pieces; the last block repeats its last piece */\n"
        f"    {lanes} p[l] = b * {w} + l < n ? b * {w} + l : n - 1;\n"
        + gather +
        f"    {name}_block(xb, yb);\n"
        f"    for (int l = 0; l < {w} && b * {w} + l < n; ++l)\n"
        f"      for (long j = 0; j < {n_out}; ++j) y[(b * {w} + l) * sy + j] = yb[j][l];\n"
        "  }\n"
        "}\n"
    )


# ---------------------------------------------------------------------------------------------
# compile, cache, load


@dataclass(frozen=True)
class Kernel:
    """A compiled per-piece function: call it with one (H, n_k) float64 array per argument group
    (each group the flattened per-piece arguments, ``flatten`` order); it returns (H, n_out)."""

    fn: Any
    n_in: tuple[int, ...]
    n_out: int
    library: str

    def __call__(self, *groups: NDArray[np.float64]) -> NDArray[np.float64]:
        if len(groups) != len(self.n_in):
            raise ValueError(f"kernel takes {len(self.n_in)} argument groups, got {len(groups)}")
        h = len(groups[0])
        arrs = [np.ascontiguousarray(g, dtype=np.float64).reshape(h, -1) for g in groups]
        for a, n in zip(arrs, self.n_in, strict=True):
            if a.shape[1] != n:
                raise ValueError(f"kernel argument group of {a.shape[1]} values per piece, expected {n}")
        out = np.empty((h, self.n_out))
        args: list[Any] = []
        for a in arrs:
            args += [a.ctypes.data, a.shape[1]]
        self.fn(h, *args, out.ctypes.data, self.n_out)
        return out


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def cache_dir() -> str:
    return os.environ.get("METATWIN_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "metatwin", "kernels")


#: bumped when the generator's output changes for the same JAX function
GENERATOR_VERSION = 2
#: no fused multiply-adds (``-ffp-contract=off``): every operation rounds as the scalar IEEE one
#: does, so the kernels give the same bits on every x86-64 machine, with or without AVX
FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")




def compile_piecewise(name: str, fn: Callable[..., Any], example: Sequence[Any], key_text: str) -> Kernel | None:
    """The C kernel of the per-piece function ``fn(*example)`` (each argument a pytree of float
    arrays, one piece; outputs concatenated flat, in ``jax.tree`` order), or None where no C
    compiler works (or ``METATWIN_KERNEL=jax``). ``key_text``: text that changes whenever ``fn``
    does (its module's source): with the argument shapes, the generator version and the JAX
    version it names the cached library."""
    if os.environ.get("METATWIN_KERNEL", "").lower() == "jax":
        return None
    cc = _compiler()
    if cc is None:
        return None
    flat_args = [jax.tree.leaves(a) for a in example]
    n_in = tuple(sum(int(np.size(x)) for x in leaves) for leaves in flat_args)
    shapes = [[np.shape(x) for x in leaves] for leaves in flat_args]
    digest = hashlib.sha256(repr((key_text, shapes, GENERATOR_VERSION, jax.__version__, FLAGS, _isa_flags(), WIDTH,
                                  cc)).encode())
    lib_path = os.path.join(cache_dir(), f"{name}-{digest.hexdigest()[:16]}.so")
    n_out_path = lib_path + ".nout"
    if not (os.path.exists(lib_path) and os.path.exists(n_out_path)):
        try:
            built = _build(name, fn, example, lib_path, cc)
        except (NotImplementedError, OSError) as err:  # a primitive without a rule, a full disk, ...
            warnings.warn(f"ckernel: {name} not compiled ({err}); JAX computes it", stacklevel=2)
            return None
        if not built:
            warnings.warn(f"ckernel: {cc} could not compile {name}; JAX computes it", stacklevel=2)
            return None
    # OpenMP threads that wait sleep rather than spin (libgomp reads this once, when it loads):
    # spinning threads of several processes on a 2-core machine slow every one of them down
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        lib = ctypes.CDLL(lib_path)
        n_out = int(open(n_out_path).read())
    except (OSError, ValueError):
        return None
    f = getattr(lib, name)
    f.restype = None
    f.argtypes = [ctypes.c_long] + [ctypes.c_void_p, ctypes.c_long] * len(n_in) + [ctypes.c_void_p, ctypes.c_long]
    return Kernel(f, n_in, n_out, lib_path)


def _build(name: str, fn: Callable[..., Any], example: Sequence[Any], lib_path: str, cc: str) -> bool:
    closed = jax.make_jaxpr(fn)(*example)
    graph = _Graph()
    args: list[Any] = []
    n_in: list[int] = []
    for group, arg in enumerate(example):
        leaves = jax.tree.leaves(arg)
        offset, sym = 0, []
        for leaf in leaves:
            a = np.empty(np.shape(leaf), dtype=object)
            for j, (i, _) in enumerate(np.ndenumerate(a)):
                a[i] = graph.node("in", val=(group, offset + j))
            offset += a.size
            sym.append(a)
        args.extend(sym)
        n_in.append(offset)
    evaluator = _Evaluator(graph)
    outs = evaluator.run(closed.jaxpr, closed.consts, args)
    flat: list[_Node] = []
    for o in outs:
        flat.extend(evaluator.obj(o).ravel().tolist())
    src = _c_source(graph, flat, name, n_in, WIDTH)
    os.makedirs(os.path.dirname(lib_path), exist_ok=True)
    with tempfile.TemporaryDirectory(dir=os.path.dirname(lib_path)) as tmp:
        c_path, so_path = os.path.join(tmp, f"{name}.c"), os.path.join(tmp, f"{name}.so")
        with open(c_path, "w") as f:
            f.write(src)
        isa = _isa_flags()
        # without the AVX flag, or OpenMP, where the compiler lacks them (no OpenMP: one thread)
        for extra in dict.fromkeys(((*isa, "-fopenmp"), ("-fopenmp",), ())):
            done = subprocess.run([cc, *FLAGS, *extra, "-o", so_path, c_path, "-lm"], capture_output=True)
            if done.returncode == 0:
                break
        else:
            return False
        with open(so_path + ".nout", "w") as f:
            f.write(str(len(flat)))
        os.replace(so_path + ".nout", lib_path + ".nout")
        os.replace(so_path, lib_path)  # atomic: a concurrent process sees the whole library or none
    return True
