"""The twin's mechanics models behind one interface, and the registry that names them.

A model turns a sample, its field and its perturbation into an assembled state (``build``), finds
the static equilibrium under beam currents from a start (``settle``) and integrates the response
to a step of the currents (``step_response``). Two are registered:

- ``corot`` (the default): corotational pieces, geometrically exact in rotation
  (:mod:`metatwin.twin.statics.corot_solver`, :mod:`metatwin.twin.dynamics_corot`);
- ``superelement``: two small-rotation superelements per segment, faster and too stiff at large
  deflection (:mod:`metatwin.twin.statics.solver`, :mod:`metatwin.twin.dynamics`).

:class:`SimSpec` names the model by key; an unknown name is refused when the settings are parsed,
listing the known ones. A new model joins with the :func:`register` decorator.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.samples import Sample
from metatwin.twin.actuation.field import FieldSpec
from metatwin.twin.statics.chord import ChordLaw
from metatwin.twin.statics.pieces import PIECE_MM
from metatwin.twin.statics.solver import StaticResult, TangentCache, build_reduced, solve_static
from metatwin.twin.statics.stiffness import beam_factors, scale_corot, scale_superelements

if TYPE_CHECKING:
    from metatwin.twin.dynamics import Damping, Response

__all__ = ["LOAD_PATHS", "MOTIONS", "Mechanics", "SimSpec", "get_model", "model_names", "register"]

F64 = NDArray[np.float64]
LOAD_PATHS = ("warm", "rest")
#: the twin's motions on a clock (``SimSpec.motion``), the default first
MOTIONS = ("linearised", "newmark")


class Mechanics(Protocol):
    """A mechanics model of the sample's rods.

    ``build`` assembles the model of ``sample`` in ``field_spec`` with the beams in ``cut`` open,
    ``point_masses`` ((beam name, arc fraction, mg)) hung on it and the beams of ``stiffness``
    ((beam name, factor)) that factor times as stiff (:mod:`metatwin.twin.statics.stiffness`), by
    the settings ``sim``; the result has ``node_dof`` ((K, 3) global dofs of the nodes'
    translations, mm) and ``n_dof``.
    ``settle`` is its static equilibrium under ``beam_current_ma`` (mA, ``sample.beams`` order),
    followed quasi-statically from the equilibrium ``q0`` (from flat when None), converged to
    ``tol_mm``; ``cache`` keeps the last factorised tangent between calls. ``step_response`` is
    the damped response to a step of beam currents from the equilibrium under
    ``current_from_ma``, sampled every ``dt_ms`` for ``duration_ms`` (ms)."""

    name: str

    def build(self, sample: Sample, field_spec: FieldSpec, sim: SimSpec, cut: tuple[str, ...],
              point_masses: tuple[tuple[str, float, float], ...],
              stiffness: tuple[tuple[str, float], ...] = ()) -> Any: ...

    def settle(self, model: Any, beam_current_ma: F64, q0: F64 | None, *, tol_mm: float,
               cache: TangentCache | None) -> StaticResult: ...

    def step_response(self, model: Any, current_from_ma: F64, current_to_ma: F64, duration_ms: float,
                      dt_ms: float, damping: Damping, tol_mm: float) -> Response: ...


_MODELS: dict[str, Mechanics] = {}
M = TypeVar("M")


def register(name: str) -> Callable[[type[M]], type[M]]:
    """Class decorator: register an instance of the class as the mechanics model ``name``."""

    def add(cls: type[M]) -> type[M]:
        if name in _MODELS:
            raise ValueError(f"mechanics model {name!r} is registered twice")
        model = cls()
        model.name = name  # type: ignore[attr-defined]
        _MODELS[name] = model  # type: ignore[assignment]
        return cls

    return add


def model_names() -> tuple[str, ...]:
    """The registered model names, the default first."""
    return tuple(_MODELS)


def get_model(name: str) -> Mechanics:
    """The registered model ``name``; an unknown name is a :class:`ConfigError` listing the known."""
    try:
        return _MODELS[name]
    except KeyError:
        known = ", ".join(f"'{n}'" for n in _MODELS)
        raise ConfigError(f"sim.model must be one of {known}, got {name!r}") from None


@dataclass(frozen=True)
class SimSpec:
    """Simulation settings. ``model``: the mechanics model's registered name (``corot``, the
    default: corotational pieces of ``piece_mm`` arc length, geometrically exact; or
    ``superelement``: two small-rotation superelements per segment, faster and too stiff at large
    deflection). ``ds_mm``: fine centre-line edge of the condensed rods; ``render_ds_mm``: edge of
    the MuJoCo rods that are rendered; ``tol_mm``: steady-state criterion (largest Newton update
    of any node, mm); ``node_joint``: 'pin' or 'rigid' crossings; ``gravity``: on/off;
    ``chord_eps`` / ``chord_post_ratio``: the superelements' chord-stretch law
    (:mod:`metatwin.twin.statics.chord`; the default ``inf`` is the exact chord stretch).
    ``load_path``: where each settle starts: ``warm`` (the default) from the last state, so the
    loads change from the last command to the next; ``rest`` from the 0 V state every time, so
    the shape is a function of the volts alone (the state reached by loading from rest, as an FEA
    run would). They differ where the sample has several stable states (its serpentines' legs can
    twist either way: docs/physics.md, "Load-path dependence"); ``rest`` costs a solve from the
    0 V state per settle. ``motion``: the twin's motion on a clock (a sequence played in time):
    ``linearised`` (the default), the quasi-static path plus the dynamics linearised about it
    (:mod:`metatwin.twin.dynamics_linearised`, time step ``linear_dt_ms``), or ``newmark``, the
    nonlinear corotational Newmark integrator (:class:`metatwin.twin.dynamics_corot.Motion`, time
    step ``motion_dt_ms``), its reference. Unknown models, load paths and motions are refused
    here, when the settings are parsed."""

    ds_mm: float = 0.05
    render_ds_mm: float = 0.3
    tol_mm: float = 1e-7
    node_joint: str = "pin"
    gravity: bool = True
    chord_eps: float = float("inf")
    chord_post_ratio: float = 1.0
    model: str = "corot"
    piece_mm: float = PIECE_MM
    load_path: str = "warm"
    motion_dt_ms: float = 0.5
    motion: str = "linearised"
    linear_dt_ms: float = 4.2

    def __post_init__(self) -> None:
        get_model(self.model)
        if not (self.motion_dt_ms > 0 and self.motion_dt_ms <= 10.0):
            raise ConfigError(f"sim.motion_dt_ms must be in (0, 10] ms, got {self.motion_dt_ms!r}")
        if self.motion not in MOTIONS:
            raise ConfigError(f"sim.motion must be 'linearised' or 'newmark', got {self.motion!r}")
        if not (self.linear_dt_ms > 0 and self.linear_dt_ms <= 50.0):
            raise ConfigError(f"sim.linear_dt_ms must be in (0, 50] ms, got {self.linear_dt_ms!r}")
        if self.load_path not in LOAD_PATHS:
            raise ConfigError(f"sim.load_path must be 'warm' or 'rest', got {self.load_path!r}")

    def chord_law(self) -> ChordLaw:
        try:
            return ChordLaw(self.chord_eps, self.chord_post_ratio)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    @property
    def mechanics(self) -> Mechanics:
        """The registered model this spec names."""
        return get_model(self.model)


@register("corot")
class Corotational:
    """Corotational pieces (:mod:`metatwin.twin.statics.corot_solver`); JAX and the compiled
    kernels are imported only when this model is built."""

    name: str

    def build(self, sample: Sample, field_spec: FieldSpec, sim: SimSpec, cut: tuple[str, ...],
              point_masses: tuple[tuple[str, float, float], ...],
              stiffness: tuple[tuple[str, float], ...] = ()) -> Any:
        from metatwin.twin.statics import corot_solver

        factors = beam_factors(sample, stiffness)
        model = corot_solver.build_corot(sample, field_spec, cut=cut, point_masses=point_masses,
                                         node_joint=sim.node_joint, ds_mm=sim.ds_mm, piece_mm=sim.piece_mm,
                                         gravity=sim.gravity)
        return scale_corot(model, factors)

    def settle(self, model: Any, beam_current_ma: F64, q0: F64 | None, *, tol_mm: float,
               cache: TangentCache | None) -> StaticResult:
        """The quasi-static path from ``q0`` (:func:`~metatwin.twin.statics.corot_solver.solve_static`).
        Where it cannot be followed (a path that stalls, a snap-through whose descent finds no
        stable state), the step relaxes as a damped sample does when its volts jump: first by
        the overdamped relaxation of the step, an energy descent under the new loads from ``q0``
        (:func:`~metatwin.twin.statics.corot_solver.relax_step`, ``settled_by = "descent"``),
        and where that too stalls by the damped dynamics of the step to rest
        (:func:`~metatwin.twin.dynamics_corot.rest_after_step`, ``settled_by = "dynamics"``),
        polished to the stable equilibrium there. The sample always ends somewhere."""
        from metatwin.twin.dynamics_corot import rest_after_step
        from metatwin.twin.statics import corot_solver

        try:
            return corot_solver.solve_static(model, beam_current_ma, q0, tol_mm=tol_mm, cache=cache)
        except DeviceError:
            pass
        start = np.zeros(model.n_dof) if q0 is None else q0
        try:
            return corot_solver.relax_step(model, beam_current_ma, start, tol_mm=tol_mm, cache=cache)
        except DeviceError:
            pass
        rest, _, used = rest_after_step(model, start, beam_current_ma, tol_mm=tol_mm)
        end = corot_solver.solve_static(model, beam_current_ma, rest, tol_mm=tol_mm, cache=cache)
        return dataclasses.replace(end, iterations=end.iterations + used, settled_by="dynamics")

    def step_response(self, model: Any, current_from_ma: F64, current_to_ma: F64, duration_ms: float,
                      dt_ms: float, damping: Damping, tol_mm: float) -> Response:
        from metatwin.twin.dynamics import check_times
        from metatwin.twin.dynamics_corot import corot_step_response

        check_times(duration_ms, dt_ms)
        return corot_step_response(model, current_from_ma, current_to_ma, duration_ms, dt_ms, damping, tol_mm)


@register("superelement")
class Superelement:
    """Small-rotation superelements (:mod:`metatwin.twin.statics.solver`)."""

    name: str

    def build(self, sample: Sample, field_spec: FieldSpec, sim: SimSpec, cut: tuple[str, ...],
              point_masses: tuple[tuple[str, float, float], ...],
              stiffness: tuple[tuple[str, float], ...] = ()) -> Any:
        from metatwin.twin.statics.patches import patch_point_masses

        # node patches: their mass at the patch edges and their bonded crossing; the arms stay
        # flexible (a half-segment cannot hold a rigid end piece), see docs/optics.md
        point_masses = point_masses + patch_point_masses(sample)
        factors = beam_factors(sample, stiffness)
        red = build_reduced(sample, field_spec, cut=cut, point_masses=point_masses, node_joint=sim.node_joint,
                            ds_mm=sim.ds_mm, gravity=sim.gravity, chord_law=sim.chord_law())
        return scale_superelements(red, factors)

    def settle(self, model: Any, beam_current_ma: F64, q0: F64 | None, *, tol_mm: float,
               cache: TangentCache | None) -> StaticResult:
        return solve_static(model, beam_current_ma, q0, tol_mm=tol_mm, cache=cache)

    def step_response(self, model: Any, current_from_ma: F64, current_to_ma: F64, duration_ms: float,
                      dt_ms: float, damping: Damping, tol_mm: float) -> Response:
        from metatwin.twin.dynamics import step_response

        return step_response(model, current_from_ma, current_to_ma, duration_ms, dt_ms, damping, tol_mm)
