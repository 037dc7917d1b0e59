"""The feasible set of port voltages, and the projection every command passes before a backend.

A voltage vector ``V`` (P,) in volts is feasible when every port lies in ``[lower_v, upper_v]`` and
every beam current ``|A V|`` (mA, ``A`` the (B, P) current matrix of the resistor network) stays
below ``max_current_ma``. The loops never hand a backend anything that has not gone through
:meth:`FeasibleSet.project`: whatever an optimiser proposes (a line-search point outside the
current limit, a finite-difference probe past a bound), the backend sees a feasible vector.

Several current matrices can be stacked (the intact network and, when a beam is known to be cut,
the cut one): the set is then the intersection, safe on both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize as so
from numpy.typing import NDArray

from metatwin.core.backend import Limits
from metatwin.core.errors import ConfigError


@dataclass(frozen=True)
class FeasibleSet:
    """Box ``[lower_v, upper_v]`` (V) per port intersected with ``|A V| <= max_current_ma`` (mA).

    ``current_matrix_ma_per_v``: (B, P). ``max_current_ma`` is the limit the loops aim for
    (the backend's limit times a safety margin, so that 12-bit quantisation cannot cross it).
    """

    lower_v: float
    upper_v: float
    current_matrix_ma_per_v: NDArray[np.float64]
    max_current_ma: float

    def __post_init__(self) -> None:
        a = self.current_matrix_ma_per_v
        if a.ndim != 2:
            raise ConfigError(f"current matrix: expected shape (B, P), got {a.shape}")
        if not self.lower_v < self.upper_v:
            raise ConfigError(f"limits: min_volts {self.lower_v} must be below max_volts {self.upper_v}")
        if not self.max_current_ma > 0:
            raise ConfigError(f"limits: max_current_ma must be > 0, got {self.max_current_ma}")
        if self.excess_ma(self.centre_v) > 0:
            raise ConfigError("limits: the mid-range voltage vector already exceeds the current limit")

    @property
    def n_ports(self) -> int:
        return int(self.current_matrix_ma_per_v.shape[1])

    @property
    def centre_v(self) -> NDArray[np.float64]:
        """(P,) every port at mid-range: equal potentials, so no current flows (V)."""
        return np.full(self.n_ports, 0.5 * (self.lower_v + self.upper_v))

    def currents_ma(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """(B,) beam currents (mA) for port voltages ``volts`` (P,)."""
        return np.asarray(self.current_matrix_ma_per_v @ np.asarray(volts, dtype=float))

    def excess_ma(self, volts: NDArray[np.float64]) -> float:
        """How far the worst beam current exceeds the limit (mA; <= 0 when within it)."""
        i = self.currents_ma(volts)
        return float(np.max(np.abs(i)) - self.max_current_ma) if i.size else -self.max_current_ma

    def is_feasible(self, volts: NDArray[np.float64], tol: float = 1e-9) -> bool:
        v = np.asarray(volts, dtype=float)
        if v.shape != (self.n_ports,) or not np.all(np.isfinite(v)):
            return False
        in_box = bool(np.all(v >= self.lower_v - tol) and np.all(v <= self.upper_v + tol))
        return in_box and self.excess_ma(v) <= tol * self.max_current_ma

    def bounds(self, lower: NDArray[np.float64] | None = None,
               upper: NDArray[np.float64] | None = None) -> so.Bounds:
        """SLSQP bounds, optionally tightened per port (a trust region)."""
        lo = np.full(self.n_ports, self.lower_v) if lower is None else np.maximum(lower, self.lower_v)
        hi = np.full(self.n_ports, self.upper_v) if upper is None else np.minimum(upper, self.upper_v)
        return so.Bounds(lo, hi)

    def slsqp_constraints(self) -> list[dict[str, Any]]:
        """The current limit as linear inequalities ``I_max -+ A V >= 0`` with constant Jacobians."""
        a = self.current_matrix_ma_per_v
        scale = 1.0 / self.max_current_ma  # constraints of order one
        a_s = a * scale
        stacked = np.vstack([-a_s, a_s])
        return [{
            "type": "ineq",
            "fun": lambda v: 1.0 - stacked @ v,
            "jac": lambda v: -stacked,
        }]

    def shrink(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Clip to the box, then move towards :attr:`centre_v` just far enough to meet the current
        limit (exact: currents are linear along the segment)."""
        v = np.clip(np.asarray(volts, dtype=float), self.lower_v, self.upper_v)
        c = self.centre_v
        g = self.currents_ma(c)
        d = self.currents_ma(v - c)
        s = 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            up = np.where(d > 0, (self.max_current_ma - g) / d, np.inf)
            dn = np.where(d < 0, (-self.max_current_ma - g) / d, np.inf)
        s = float(min(1.0, np.min(up, initial=np.inf), np.min(dn, initial=np.inf)))
        if s >= 1.0:
            return v
        return np.asarray(c + max(0.0, s * (1.0 - 1e-9)) * (v - c))

    def project(self, volts: NDArray[np.float64]) -> NDArray[np.float64]:
        """The feasible point nearest ``volts`` (P,) (Euclidean, V); NaN or inf raise ConfigError.

        Box violations are clipped; a current violation is resolved by a small quadratic programme
        (SLSQP) started from :meth:`shrink`, whose result is always feasible and is kept if the QP
        fails. The returned vector always satisfies :meth:`is_feasible`.
        """
        v = np.asarray(volts, dtype=float).reshape(-1)
        if v.shape != (self.n_ports,):
            raise ConfigError(f"volts: expected {self.n_ports} port voltages, got {v.size}")
        if not np.all(np.isfinite(v)):
            raise ConfigError("volts: the optimiser proposed a NaN or infinite port voltage")
        clipped = np.clip(v, self.lower_v, self.upper_v)
        if self.excess_ma(clipped) <= 0.0:
            return clipped
        start = self.shrink(clipped)
        res = so.minimize(
            lambda x: float(np.sum((x - v) ** 2)), start, jac=lambda x: 2.0 * (x - v),
            method="SLSQP", bounds=self.bounds(), constraints=self.slsqp_constraints(),
            options={"maxiter": 200, "ftol": 1e-14},
        )
        out = self.shrink(np.asarray(res.x))  # clips any tolerance-sized overshoot
        return out if np.sum((out - v) ** 2) < np.sum((start - v) ** 2) else start


def feasible_set(limits: Limits, current_matrices: Sequence[NDArray[np.float64]],
                 margin: float = 0.99) -> FeasibleSet:
    """The set the loops command within: ``limits`` with the current limit times ``margin``
    (0 < margin <= 1), over the intersection of the given (B_i, P) current matrices."""
    if not 0.0 < margin <= 1.0:
        raise ConfigError(f"limits.current_margin must be in (0, 1], got {margin!r}")
    if not current_matrices:
        raise ConfigError("feasible set: at least one current matrix is needed")
    a = np.vstack([np.asarray(m, dtype=float) for m in current_matrices])
    return FeasibleSet(limits.min_volts, limits.max_volts, a, limits.max_current_ma * margin)
