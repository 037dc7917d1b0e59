"""Resistor network of the gold traces: node potentials and beam currents from port voltages.

Pure numpy/scipy. Each beam segment is one resistor ``R = rho * s / (w * t)`` with ``s`` its
serpentine arc length. Port potentials are imposed; node potentials follow from Kirchhoff's
current law, ``L_nn phi_n = -L_np V``, solved with a sparse LU factorisation that is computed once
per network. A cut beam is an open circuit (its conductance is zero); a node left floating by cuts
takes the mean potential of its connected neighbours' component (no current flows through it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError
from metatwin.core.geometry import beam_length_mm, serpentine_centerline
from metatwin.core.samples import Sample


def beam_resistances_ohm(sample: Sample) -> NDArray[np.float64]:
    """(B,) resistance of every beam segment, in ``sample.beams`` order (ohm)."""
    au = sample.au
    area_m2 = au.width_um * 1e-6 * au.thickness_nm * 1e-9
    lengths = {}
    out = np.empty(len(sample.beams))
    for i, beam in enumerate(sample.beams):
        chord = round(beam_length_mm(beam), 9)
        if chord not in lengths:
            lengths[chord] = serpentine_centerline(sample.serpentine, chord).length_mm
        out[i] = au.resistivity_ohm_m * lengths[chord] * 1e-3 / area_m2
    return out


@dataclass(frozen=True)
class Solution:
    """Node potentials (V), beam currents (mA, positive from ``start`` to ``end``), port currents
    (mA, positive into the sample)."""

    node_volts: NDArray[np.float64]
    beam_current_ma: NDArray[np.float64]
    port_current_ma: NDArray[np.float64]

    @property
    def max_current_ma(self) -> float:
        return float(np.max(np.abs(self.beam_current_ma))) if self.beam_current_ma.size else 0.0


@dataclass(frozen=True)
class Network:
    """The linear map from port voltages to node potentials and beam currents of one sample.

    ``cut`` lists beam names that are open circuits. Build once (:func:`build_network`), then
    :meth:`solve` any number of voltage vectors, or use the matrices :attr:`current_matrix`
    (beam currents = ``current_matrix @ V``, mA per V) for optimisation.
    """

    sample: Sample
    resistance_ohm: NDArray[np.float64]
    conductance_s: NDArray[np.float64]
    incidence: sp.csr_matrix  # (B, K + P): +1 at start, -1 at end; columns nodes then ports
    node_matrix: NDArray[np.float64]  # (K, P): node potentials per port volt
    current_matrix: NDArray[np.float64] = field(repr=False)  # (B, P) mA per V

    def check_volts(self, volts: NDArray[np.float64] | list[float]) -> NDArray[np.float64]:
        v = np.asarray(volts, dtype=float)
        if v.shape != (self.sample.n_ports,):
            raise ConfigError(
                f"volts: expected {self.sample.n_ports} port voltages ({', '.join(self.sample.port_names)}),"
                f" got {v.size}"
            )
        if not np.all(np.isfinite(v)):
            raise ConfigError("volts: every port voltage must be a finite number (got NaN or inf)")
        return v

    def solve(self, volts: NDArray[np.float64] | list[float]) -> Solution:
        v = self.check_volts(volts)
        node_v = self.node_matrix @ v
        beam_i = self.current_matrix @ v
        p = self.sample.n_ports
        k = self.sample.n_nodes
        inc_ports = self.incidence[:, k : k + p].toarray()
        # current into the sample at a port: sum over beams starting there of +I, ending there -I
        port_i = inc_ports.T @ beam_i
        return Solution(node_v, beam_i, port_i)


def build_network(sample: Sample, cut: tuple[str, ...] = ()) -> Network:
    """Assemble and factorise the network of ``sample`` with the beams in ``cut`` open."""
    names = [b.name for b in sample.beams]
    for c in cut:
        if c not in names:
            raise ConfigError(f"cut: no beam named '{c}' in sample {sample.name}")
    k, p = sample.n_nodes, sample.n_ports
    index = {n: i for i, n in enumerate(sample.node_names)}
    index.update({n: k + i for i, n in enumerate(sample.port_names)})
    res = beam_resistances_ohm(sample)
    g = np.where(np.isin(names, list(cut)), 0.0, 1.0 / res)
    rows, cols, vals = [], [], []
    for bi, beam in enumerate(sample.beams):
        rows += [bi, bi]
        cols += [index[beam.start], index[beam.end]]
        vals += [1.0, -1.0]
    inc = sp.csr_matrix((vals, (rows, cols)), shape=(len(names), k + p))
    lap = (inc.T @ sp.diags(g) @ inc).tocsc()
    l_nn = lap[:k, :k]
    l_np = lap[:k, k:]
    # floating components (all their beams cut) get a tiny leak to keep the system regular
    diag = np.asarray(l_nn.diagonal()).ravel()
    leak = np.where(diag == 0.0, 1.0, 0.0) * 1e-12
    l_nn = (l_nn + sp.diags(leak)).tocsc()
    node_matrix = np.asarray(spla.splu(l_nn).solve(-l_np.toarray()))
    full = np.vstack([node_matrix, np.eye(p)])  # (K+P, P): potentials per port volt
    current = (sp.diags(g * 1e3) @ inc @ full)  # mA per V
    return Network(sample, res, g, inc, node_matrix, np.asarray(current))


def random_drive(rng: np.random.Generator, current_matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    """A random drive within the paper's limits: port volts uniform in 0-4 V, scaled down onto the
    27.5 mA beam-current limit where they pass it (``current_matrix``: (B, P) mA per V)."""
    v = rng.uniform(0.0, 4.0, current_matrix.shape[1])
    return np.asarray(v * min(1.0, 27.5 / float(np.abs(current_matrix @ v).max())))
