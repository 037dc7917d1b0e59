"""The multifunction loss of the optical task and its gradient (pure numpy).

``L(V) = w_optic d(V) + w_shape (u5(V) - u5*)^2`` with ``d = |D|`` the distance between the two
spots on the screen (``D`` (2,) = spot 1 - spot 2, mm) and ``u5`` the held node's displacement
(mm): the paper's linear combination of the optical and the structural error (Supplementary Note
S14). ``d`` is a cone at the overlap (its gradient jumps there), so the optimisers see it with its
tip rounded, ``d_s = sqrt(d^2 + s^2) - s`` (``smooth_mm`` s; 0 gives ``d``), which differs from
``d`` by less than ``s`` and has the same minimum; what is reported is always the exact ``L``.

The gradient is assembled from the two parts' Jacobians: ``dD/dV`` (2, P), mm/V (measured by
finite differences of the spots on the plant) and ``du5/dV`` (P,), mm/V (from the linear model's
row of C, or measured):

    dL/dV = w_optic (D / sqrt(d^2 + s^2))^T dD/dV + 2 w_shape (u5 - u5*) du5/dV
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["LossTerms", "loss_gradient", "loss_terms", "smoothed_distance", "smoothed_loss"]

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class LossTerms:
    """The loss's two terms and their sum: ``optic = w_optic d`` and ``shape = w_shape (u5 -
    u5*)^2`` (the exact ones, not smoothed)."""

    optic: float
    shape: float

    @property
    def total(self) -> float:
        return self.optic + self.shape


def smoothed_distance(delta_mm: F64, smooth_mm: float) -> float:
    """``sqrt(|D|^2 + s^2) - s`` (mm): the spot distance with the cone's tip rounded over ``s``."""
    d2 = float(np.sum(np.asarray(delta_mm, dtype=float) ** 2))
    return float(np.sqrt(d2 + smooth_mm**2) - smooth_mm)


def loss_terms(delta_mm: F64, u5_mm: float, u5_target_mm: float, w_optic: float, w_shape: float) -> LossTerms:
    """The exact terms of ``L`` for the spot difference ``delta_mm`` (2,) and ``u5_mm``."""
    d = float(np.linalg.norm(np.asarray(delta_mm, dtype=float)))
    return LossTerms(w_optic * d, w_shape * (float(u5_mm) - u5_target_mm) ** 2)


def smoothed_loss(delta_mm: F64, u5_mm: float, u5_target_mm: float, w_optic: float, w_shape: float,
                  smooth_mm: float) -> float:
    """``w_optic d_s + w_shape (u5 - u5*)^2``: what the SLSQP loops minimise."""
    return w_optic * smoothed_distance(delta_mm, smooth_mm) + w_shape * (float(u5_mm) - u5_target_mm) ** 2


def loss_gradient(delta_mm: F64, jac_delta_mm_per_v: F64, u5_mm: float, grad_u5_mm_per_v: F64,
                  u5_target_mm: float, w_optic: float, w_shape: float, smooth_mm: float) -> F64:
    """(P,) gradient of :func:`smoothed_loss` (per V) from ``D`` (2,), its Jacobian (2, P), ``u5``
    and its gradient (P,). At ``D = 0`` with ``s = 0`` the optical part is taken as 0 (a
    subgradient)."""
    dlt = np.asarray(delta_mm, dtype=float)
    den = float(np.sqrt(dlt @ dlt + smooth_mm**2))
    unit = dlt / den if den > 0 else np.zeros(2)
    jac = np.asarray(jac_delta_mm_per_v, dtype=float)
    return np.asarray(w_optic * unit @ jac + 2.0 * w_shape * (float(u5_mm) - u5_target_mm)
                      * np.asarray(grad_u5_mm_per_v, dtype=float))
