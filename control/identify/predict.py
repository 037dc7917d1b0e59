"""The twin in the fit's loop: the node heights it predicts for the measured drives at a parameter
set, and their derivatives in the fitted parameters.

:class:`ParametricTwin` gives the mechanics model at a :class:`~metatwin.control.identify.keys.TwinSetup`:
for the corotational model, from one build by replacing the tensors the parameter enters
(:mod:`metatwin.twin.sensitivity`: the field's strength, direction and pose, Young's modulus, beam
stiffness factors, the point mass), and by a new build where a section or density changes (or on
the superelement model). :class:`TwinChain` settles the drives in the device's order, each from
the state the one before left: the device's load path, at every parameter set.

Derivatives (:meth:`TwinChain.jacobian`): on the corotational model the twin's own, ``dq/dp =
-H^-1 dg/dp`` at every drive's equilibrium, for every parameter the tensors carry; by finite
differences otherwise (one twin per parameter, every drive settled from its current state: the
derivative along the branch the load path is on), those columns fanned out over a
:class:`~metatwin.control.identify.fanout.Mapper`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.control.identify.data import Drives
from metatwin.control.identify.fanout import Mapper
from metatwin.control.identify.keys import FitKey, TwinSetup, nominal_value, with_values
from metatwin.core.errors import ConfigError, DeviceError
from metatwin.core.network import build_network
from metatwin.twin.statics.solver import TangentCache
from metatwin.twin.statics.stiffness import beam_factors

__all__ = ["FD_STEP", "ParametricTwin", "TwinChain", "build_model"]

F64 = NDArray[np.float64]

#: finite-difference steps in fit units: relative for log keys, mm or deg for the pose and angle,
#: mg for a mass (the equilibria are settled to 0.1 nm, so 1e-3 of a mm-scale shape is exact to 1e-4)
FD_STEP = {"log": 2e-3, "lin": 2e-2}
#: the central difference of the Lorentz tensors in the field's geometry (mm or deg): they are
#: smooth, so this is exact to round-off in practice
GEOMETRY_STEP = 1e-2


def build_model(setup: TwinSetup) -> Any:
    """The mechanics model of ``setup`` built from scratch."""
    p = setup.perturbation
    return setup.sim.mechanics.build(setup.sample, setup.field, setup.sim, p.cut, p.point_masses,
                                     p.stiffness_factors)


def _structure(setup: TwinSetup) -> tuple[Any, ...]:
    """What the re-parametrised corotational model cannot change: everything but the field,
    Young's modulus, the stiffness factors and the mass's size."""
    smp = dataclasses.replace(setup.sample, pi=dataclasses.replace(setup.sample.pi, young_gpa=1.0))
    p = setup.perturbation
    return smp, p.cut, p.mass_beam, p.mass_at, setup.sim


class ParametricTwin:
    """The mechanics model at a setup, from as few builds as possible (see the module doc).

    ``donor``: a model built already at another setup (the plant twin of a rehearsal) that this
    one can start from where the two differ only in what the tensors carry: its tensors are then
    replaced by this setup's (no build; nothing of the donor's values is left in the model)."""

    def __init__(self, setup: TwinSetup, donor: tuple[TwinSetup, Any] | None = None) -> None:
        self.builds = 0
        if donor is not None and setup.sim.model == "corot" and _structure(donor[0]) == _structure(setup):
            self._adopt(*donor)
            self.model(setup)
        else:
            self._rebuild(setup)

    @property
    def corot(self) -> bool:
        return self.base.sim.model == "corot"

    def _rebuild(self, setup: TwinSetup) -> None:
        self._adopt(setup, build_model(setup))
        self.builds += 1

    def _adopt(self, setup: TwinSetup, model: Any) -> None:
        self.base = setup
        self.base_model = model
        self._last: tuple[TwinSetup, Any] = (setup, self.base_model)
        self._lorentz: dict[Any, dict[str, F64]] = {}
        self.unit_mass: tuple[dict[str, F64], F64] | None = None
        if self.corot:
            from metatwin.twin import sensitivity

            p = setup.perturbation
            self._lorentz[setup.field] = dict(self.base_model.pieces.per_ma)
            self._lorentz_map = sensitivity.LorentzMap(self.base_model)
            if p.mass_beam:
                names = [b.name for b in setup.sample.beams]
                self.unit_mass = sensitivity.point_mass_fixed(self.base_model, names.index(p.mass_beam), p.mass_at,
                                                              setup.sim.gravity)

    def piece_factors(self, setup: TwinSetup) -> F64:
        """(H,) each corotational piece's stiffness factor (its beam's)."""
        s = np.ones(len(self.base_model.pieces.beam_of))
        for beam, f in beam_factors(setup.sample, setup.perturbation.stiffness_factors).items():
            s[self.base_model.pieces.beam_of == beam] = f
        return s

    def per_ma(self, field: Any) -> dict[str, F64]:
        """The Lorentz tensors per mA in ``field`` (cached)."""
        if field not in self._lorentz:
            if len(self._lorentz) > 32:
                self._lorentz = {self.base.field: self._lorentz[self.base.field]}
            geometry = dataclasses.replace(field, tesla=self.base.field.tesla)
            if geometry in self._lorentz and self.base.field.tesla:
                ratio = field.tesla / self.base.field.tesla
                self._lorentz[field] = {k: v * ratio for k, v in self._lorentz[geometry].items()}
            else:
                self._lorentz[field] = self._lorentz_map(field)
        return self._lorentz[field]

    def model(self, setup: TwinSetup) -> Any:
        """The model at ``setup``."""
        if self._last[0] == setup:
            return self._last[1]
        if not self.corot or _structure(setup) != _structure(self.base):
            self._rebuild(setup)
            return self.base_model
        from metatwin.twin.sensitivity import with_tensors

        b = self.base
        pcs = self.base_model.pieces
        ratio = setup.sample.pi.young_gpa / b.sample.pi.young_gpa * self.piece_factors(setup) / self.piece_factors(b)
        fixed, end = pcs.fixed, pcs.end_mass_mg
        dm = setup.perturbation.mass_mg - b.perturbation.mass_mg
        if dm and self.unit_mass is not None:
            fixed = {k: pcs.fixed[k] + dm * self.unit_mass[0][k] for k in pcs.fixed}
            end = pcs.end_mass_mg + dm * self.unit_mass[1]
        model = with_tensors(self.base_model, k=pcs.const["k"] * ratio[:, None, None], per_ma=self.per_ma(setup.field),
                             fixed=fixed, end_mass_mg=end)
        self._last = (setup, model)
        return model


def _heights(model: Any, q: F64) -> F64:
    return np.asarray(q[model.node_dof[:, 2]], dtype=float)


#: how the chain's settles ended (``settled_by`` -> count) and their Newton iterations, for the report
SETTLE_STATS: dict[str, int] = {}


def _settle(setup: TwinSetup, model: Any, current: F64, q0: F64 | None, cache: TangentCache | None = None) -> F64:
    mech = setup.sim.mechanics
    try:
        res = mech.settle(model, current, q0, tol_mm=setup.sim.tol_mm, cache=cache)
    except DeviceError:
        if q0 is None:
            raise
        res = mech.settle(model, current, None, tol_mm=setup.sim.tol_mm, cache=None)
    SETTLE_STATS[res.settled_by] = SETTLE_STATS.get(res.settled_by, 0) + 1
    SETTLE_STATS["iterations"] = SETTLE_STATS.get("iterations", 0) + res.iterations
    return np.asarray(res.q)


@dataclasses.dataclass(frozen=True)
class _ChainTask:
    """A finite-difference column: ``setup`` settled at every drive from ``starts`` (the
    current states), the zero state from ``zero_start`` (and the intact one from ``intact_start``)."""

    setup: TwinSetup
    currents: F64
    starts: tuple[F64, ...]
    zero_start: F64
    intact_start: F64 | None


def _chain_heights(task: _ChainTask) -> tuple[F64, F64]:
    """(K,) zero heights and (n, K) drive heights of a column's twin (module level: it runs in
    worker processes too)."""
    model = build_model(task.setup)
    zero = _heights(model, _settle(task.setup, model, np.zeros(task.currents.shape[1]), task.zero_start))
    if task.intact_start is not None:
        intact = task.setup.intact()
        m0 = build_model(intact)
        zero = _heights(m0, _settle(intact, m0, np.zeros(task.currents.shape[1]), task.intact_start))
    z = np.array([_heights(model, _settle(task.setup, model, c, s)) for c, s in zip(task.currents, task.starts,
                                                                                   strict=True)])
    return zero, z.reshape(len(task.starts), -1)


class TwinChain:
    """The drives settled in order on the twin at a setup (see the module doc).

    ``predict(setup, n)`` gives the node heights (n, K, mm) of the first ``n`` drives measured
    from the zero state (the drives' ``zero``), without the stereo scale; ``jacobian`` their
    derivatives (n, K, p) in the fit keys' units at the last predicted setup.

    A prediction along the path (``follow = "path"``) follows the device's load path at that
    setup: the 0 V state (from the last one's: it is unique, the sag under gravity), then each
    drive from the state the drive before left (from the 0 V state where the device was reset),
    as the device was driven: a function of the parameters alone, whatever was predicted before.
    Following the parameters instead (``"parameters"``: each drive from its own last state) is
    cheaper for the small steps of a converging fit, but a state carried over from other
    parameters can sit on another branch of the serpentines' stable states than the load path
    reaches; the fit therefore ends on the path (:func:`metatwin.control.identify.fit.fit_twin`)."""

    def __init__(self, setup: TwinSetup, drives: Drives, mapper: Mapper | None = None,
                 donor: tuple[TwinSetup, Any] | None = None) -> None:
        self.drives = drives
        self.twin = ParametricTwin(setup, donor)
        self.intact = ParametricTwin(setup.intact()) if drives.zero == "intact" else None
        net = build_network(setup.sample, cut=setup.perturbation.cut)
        self.currents = np.asarray(drives.volts_v, dtype=float) @ net.current_matrix.T  # (N, B) mA
        self.mapper = mapper or Mapper("serial", 1)
        self.states: list[F64 | None] = [None] * drives.n_drives
        self.q0: F64 | None = None
        self.q0_intact: F64 | None = None
        self.settles = 0
        self._setup: TwinSetup | None = None
        self._n = 0

    # ----- prediction -----------------------------------------------------------------------
    def predict(self, setup: TwinSetup, n: int, follow: str = "path") -> F64:
        """(n, K) heights (mm) of drives ``0..n-1`` from the zero state at ``setup``: along the
        device's load path (``follow = "path"``), or each drive from its own state at the last
        prediction (``"parameters"``: a small change of the parameters is a few Newton steps
        where the path from 0 V may snap through on its way; the fit checks its end on the path)."""
        model = self.twin.model(setup)
        none = np.zeros(self.currents.shape[1])
        # along the path, each settle hands its last tangent to the next, as the twin backend's do
        cache = TangentCache() if follow == "path" else None
        self.q0 = _settle(setup, model, none, self.q0, cache)
        zero = _heights(model, self.q0)
        if self.intact is not None:
            intact = setup.intact()
            m0 = self.intact.model(intact)
            self.q0_intact = _settle(intact, m0, none, self.q0_intact)
            zero = _heights(m0, self.q0_intact)
        out = np.empty((n, len(zero)))
        prev = self.q0
        for i in range(n):
            own = self.states[i] if follow == "parameters" else None
            q = _settle(setup, model, self.currents[i], own if own is not None else
                        self.q0 if self.drives.restart[i] else prev, cache)
            self.states[i] = q
            self.settles += 1
            prev = q
            out[i] = _heights(model, q) - zero
        self._setup, self._n = setup, n
        return out

    # ----- derivatives ----------------------------------------------------------------------
    def jacobian(self, keys: Sequence[FitKey]) -> F64:
        """(n, K, p) derivatives of the last prediction's heights in the keys' fit units."""
        setup, n = self._setup, self._n
        if setup is None:
            raise DeviceError("jacobian: predict first")
        p = len(keys)
        k_nodes = len(self.twin.base_model.node_dof)
        jac = np.zeros((n, k_nodes, p))
        twin_keys = [j for j, k in enumerate(keys) if k.kind != "measurement"]
        sens = [j for j in twin_keys if self.twin.corot and keys[j].kind != "rebuild"]
        fd = [j for j in twin_keys if j not in sens]
        if sens:
            self._sensitivity_columns(setup, [keys[j] for j in sens], n, jac, sens)
        if fd:
            self._fd_columns(setup, [keys[j] for j in fd], n, jac, fd)
        return jac

    def _rhs(self, setup: TwinSetup, model: Any, q: F64, current: F64, keys: Sequence[FitKey],
             twin: ParametricTwin) -> F64:
        """(n_dof, p) ``dg/du`` at ``q`` for each key (fit units)."""
        from metatwin.twin import sensitivity as S

        cols = np.zeros((model.n_dof, len(keys)))
        pcs = model.pieces
        loaded = bool(np.any(current))
        stiff = [j for j, k in enumerate(keys) if k.kind == "stiffness"]
        if stiff:
            index = {b.name: i for i, b in enumerate(setup.sample.beams)}
            groups = [pcs.beam_of == index[keys[j].beam] for j in stiff]
            cols[:, stiff] = S.tensor_gradients(model, q, k=pcs.const["k"], groups=groups)
        for j, key in enumerate(keys):
            if key.kind == "young":
                cols[:, j] = S.tensor_gradients(model, q, k=pcs.const["k"])
            elif key.kind == "tesla" and loaded:
                cols[:, j] = S.tensor_gradients(model, q, loads=S.current_loads(model, pcs.per_ma, current))
            elif key.kind == "mass" and twin.unit_mass is not None:
                cols[:, j] = S.tensor_gradients(model, q, loads=twin.unit_mass[0])
            elif key.kind == "geometry" and loaded:
                cols[:, j] = S.tensor_gradients(model, q, loads=S.current_loads(model, self._d_per_ma(setup, key),
                                                                               current))
        return cols

    def _d_per_ma(self, setup: TwinSetup, key: FitKey) -> dict[str, F64]:
        leaf = key.key.removeprefix("field.")
        v = getattr(setup.field, leaf)
        hi = self.twin.per_ma(dataclasses.replace(setup.field, **{leaf: v + GEOMETRY_STEP}))
        lo = self.twin.per_ma(dataclasses.replace(setup.field, **{leaf: v - GEOMETRY_STEP}))
        return {k: (hi[k] - lo[k]) / (2 * GEOMETRY_STEP) for k in hi}

    def _sensitivity_columns(self, setup: TwinSetup, keys: list[FitKey], n: int, jac: F64, cols: list[int]) -> None:
        from metatwin.twin.sensitivity import EquilibriumTangent

        model = self.twin.model(setup)
        nz = model.node_dof[:, 2]
        zero_i = np.zeros(self.currents.shape[1])
        assert self.q0 is not None
        dzero = EquilibriumTangent(model, self.q0, zero_i).rows(nz, self._rhs(setup, model, self.q0, zero_i, keys,
                                                                               self.twin))
        if self.intact is not None and self.q0_intact is not None:
            intact = setup.intact()
            m0 = self.intact.model(intact)
            dzero = EquilibriumTangent(m0, self.q0_intact, zero_i).rows(
                m0.node_dof[:, 2], self._rhs(intact, m0, self.q0_intact, zero_i, keys, self.intact))
        for i in range(n):
            q = self.states[i]
            assert q is not None
            dz = EquilibriumTangent(model, q, self.currents[i]).rows(
                nz, self._rhs(setup, model, q, self.currents[i], keys, self.twin))
            jac[i][:, cols] = dz - dzero

    def _fd_columns(self, setup: TwinSetup, keys: list[FitKey], n: int, jac: F64, cols: list[int]) -> None:
        base = self.predict_heights_now(n)
        assert self.q0 is not None
        tasks = []
        for key in keys:
            h = FD_STEP[key.scale]
            u = key.to_fit(nominal_value(setup, key)) + h
            tasks.append(_ChainTask(with_values(setup, {key.key: key.from_fit(u)}), self.currents[:n],
                                    tuple(q for q in self.states[:n] if q is not None), self.q0,
                                    self.q0_intact))
        for col, key, (zero, z) in zip(cols, keys, self.mapper(_chain_heights, tasks), strict=True):
            jac[:, :, col] = ((z - zero[None, :]) - base) / FD_STEP[key.scale]
        self.settles += n * len(keys)

    def predict_heights_now(self, n: int) -> F64:
        """(n, K) heights of the current states from the zero state (no settle)."""
        assert self._setup is not None and self.q0 is not None
        model = self.twin.model(self._setup)
        zero = _heights(model, self.q0)
        if self.intact is not None and self.q0_intact is not None:
            zero = _heights(self.intact.model(self._setup.intact()), self.q0_intact)
        return np.array([_heights(model, q) for q in self.states[:n] if q is not None]) - zero[None, :]

    # ----- the time response's first mode --------------------------------------------------
    def first_mode(self, setup: TwinSetup) -> float:
        """The first mode (Hz) at the 0 V state of the last prediction (made at ``setup``)."""
        from metatwin.twin.sensitivity import first_mode_hz

        if not self.twin.corot:
            raise ConfigError("--f1-hz: the first mode is fitted on the corotational model (sim.model = corot)")
        assert self.q0 is not None
        return first_mode_hz(self.twin.model(setup), self.q0)

    def first_mode_gradient(self, setup: TwinSetup, keys: Sequence[FitKey]) -> F64:
        """(p,) derivatives of :meth:`first_mode` in the keys' fit units, by finite differences (a
        model at each perturbed value, its 0 V state settled from the current one)."""
        from metatwin.twin.sensitivity import first_mode_hz

        f0 = self.first_mode(setup)
        out = np.zeros(len(keys))
        assert self.q0 is not None
        for j, key in enumerate(keys):
            if key.kind == "measurement":
                continue
            h = FD_STEP[key.scale]
            moved = with_values(setup, {key.key: key.from_fit(key.to_fit(nominal_value(setup, key)) + h)})
            model = build_model(moved) if key.kind == "rebuild" else self.twin.model(moved)
            q0 = _settle(moved, model, np.zeros(self.currents.shape[1]), self.q0)
            out[j] = (first_mode_hz(model, q0) - f0) / h
        self.twin.model(setup)  # (back to the setup's own model)
        return out
