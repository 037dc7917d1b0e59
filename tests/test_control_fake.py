"""A fake plant for the control tests (lives in tests only), and tests of the fake itself.

Physics-shaped but small: beam currents from the real resistor network, a vertical Lorentz force
per beam proportional to its current (sign by its axis against a diagonal field), shared by the
beam's end nodes, and node displacements from a grounded graph-Laplacian stiffness. That gives
``u_lin = C V`` with the real network's structure (``C @ 1 = 0``). The plant adds a stiffening
cubic term ``u = u_lin - alpha * u_lin**3 / s**2`` and optional Gaussian measurement noise;
frames carry ``truth_dz_mm`` and blank images. Every apply is recorded and checked.
"""

from __future__ import annotations

import numpy as np

from metatwin.control.measurement import Reading
from metatwin.core.backend import Frame, Limits, check_limits
from metatwin.core.network import build_network
from metatwin.core.samples import Sample, get_sample


def true_coupling(sample: Sample, gain_mm_per_ma: float = 0.12, row_gain: float = 1.0,
                  col_gain: float = 1.0) -> np.ndarray:
    """(K, P) linear coupling of the fake physics (mm per V); ``row_gain``/``col_gain`` scale the
    force on row/column beams (a turned field: stronger on one axis, weaker on the other)."""
    net = build_network(sample)
    k = sample.n_nodes
    idx = {n: i for i, n in enumerate(sample.node_names)}
    share = np.zeros((k, len(sample.beams)))
    stiff = np.eye(k) * 1.0
    for b, beam in enumerate(sample.beams):
        sign = row_gain if beam.axis == "row" else -col_gain
        ends = [idx[n] for n in (beam.start, beam.end) if n in idx]
        for i in ends:
            share[i, b] += 0.5 * sign
        if len(ends) == 2:
            i, j = ends
            stiff[i, i] += 1.0
            stiff[j, j] += 1.0
            stiff[i, j] -= 1.0
            stiff[j, i] -= 1.0
        else:
            stiff[ends[0], ends[0]] += 1.0
    return np.asarray(gain_mm_per_ma * np.linalg.solve(stiff, share @ net.current_matrix))


class FakePlant:
    """A :class:`~metatwin.core.backend.Backend` with ``u = u_lin - alpha u_lin^3 / s^2`` (mm)."""

    def __init__(self, sample: Sample | None = None, *, alpha: float = 0.0, scale_mm: float = 2.0,
                 noise_mm: float = 0.0, gain: float = 1.0, seed: int = 0,
                 c_mm_per_v: np.ndarray | None = None, quantise_v: float = 0.0) -> None:
        self.sample = sample or get_sample("4x4")
        self.net = build_network(self.sample)
        self.c = true_coupling(self.sample) * gain if c_mm_per_v is None else c_mm_per_v
        self.alpha = alpha
        self.scale_mm = scale_mm
        self.noise_mm = noise_mm
        self.quantise_v = quantise_v
        self.rng = np.random.default_rng(seed)
        self._limits = Limits()
        self.applied: list[np.ndarray] = []
        self.volts = np.zeros(self.sample.n_ports)
        self.closed = False

    @property
    def n_ports(self) -> int:
        return self.sample.n_ports

    @property
    def limits(self) -> Limits:
        return self._limits

    def shape_mm(self, volts: np.ndarray) -> np.ndarray:
        lin = self.c @ volts
        return np.asarray(lin - self.alpha * lin**3 / self.scale_mm**2)

    def apply(self, volts: np.ndarray) -> np.ndarray:
        v = check_limits(volts, self._limits, self.net.current_matrix, self.n_ports)
        if self.quantise_v:
            v = np.round(v / self.quantise_v) * self.quantise_v
        self.applied.append(v.copy())
        self.volts = v
        return v.copy()

    def capture(self) -> Frame:
        truth = self.shape_mm(self.volts)
        blank = np.zeros((4, 4, 3), dtype=np.uint8)
        xyz = np.column_stack([self.sample.node_xy_mm, truth])
        return Frame(blank, blank, self.volts.copy(), 0.0, 0.0, xyz, truth)

    def measure(self, frame: Frame) -> Reading:
        """A noisy stand-in for the stereo pipeline: truth plus N(0, noise_mm)."""
        dz = np.asarray(frame.truth_dz_mm, dtype=float)
        if self.noise_mm:
            dz = dz + self.rng.normal(0.0, self.noise_mm, dz.shape)
        return Reading(dz, np.ones(dz.shape, dtype=bool))

    def reset(self) -> None:
        self.volts = np.zeros(self.n_ports)

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> FakePlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def test_fake_coupling_is_linear_and_only_differences_matter():
    plant = FakePlant()
    ones = np.ones(plant.n_ports)
    assert np.allclose(plant.c @ ones, 0.0, atol=1e-12)
    v = np.linspace(0.5, 3.5, plant.n_ports)
    assert np.allclose(plant.shape_mm(v), plant.c @ v)
    assert np.max(np.abs(plant.c)) > 0.05  # mm per V: several-mm shapes within 0-4 V


def test_fake_refuses_unsafe_volts():
    import pytest

    from metatwin.core.errors import LimitError

    plant = FakePlant()
    with pytest.raises(LimitError):
        plant.apply(np.full(plant.n_ports, 4.5))
    assert plant.applied == []
