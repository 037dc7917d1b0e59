"""The paper's samples as checked, frozen values, and their topology.

Units are in the field names: ``_mm``, ``_um``, ``_nm``, ``_gpa``, ``_g_cm3``, ``_ohm_m``.

Topology and naming (used by every command and JSON output):

- Rows run along +x and are numbered ``r = 0 .. N-1`` from -y to +y; columns run along +y and are
  numbered ``c = 0 .. M-1`` from -x to +x. The sample is centred on the origin of its frame.
- Nodes are named ``n{r}_{c}`` and ordered row-major (``n0_0, n0_1, ..., n{N-1}_{M-1}``).
- Ports (the voltage vector order) are ``W0..W{N-1}`` (row starts, x = -L/2), ``E0..E{N-1}``
  (row ends, x = +L/2), ``S0..S{M-1}`` (column starts, y = -W/2), ``N0..N{M-1}`` (column ends,
  y = +W/2): 2(N+M) ports. A sample without column beams (``1x8-beams``) has only W and E ports;
  its "nodes" are marker points at the beam midpoints.
- Beams (resistor-network branches and rod segments) are ``row{r}.{k}`` (k = 0..M, from W to E)
  and ``col{c}.{k}`` (k = 0..N, from S to N); each runs ``from`` -> ``to`` (port or node names).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from metatwin.core.errors import ConfigError


def _positive(owner: str, **values: float) -> None:
    for key, value in values.items():
        if not (value > 0 and np.isfinite(value)):
            raise ConfigError(f"{owner}.{key} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class PolyimideSpec:
    """The polyimide ribbon that carries the gold trace (paper: 7.5 um thick, 160 um wide)."""

    young_gpa: float = 2.5
    poisson: float = 0.34
    density_g_cm3: float = 1.42
    thickness_um: float = 7.5
    width_um: float = 160.0

    def __post_init__(self) -> None:
        _positive("pi", young_gpa=self.young_gpa, density_g_cm3=self.density_g_cm3,
                  thickness_um=self.thickness_um, width_um=self.width_um)
        if not 0.0 <= self.poisson < 0.5:
            raise ConfigError(f"pi.poisson must be in [0, 0.5), got {self.poisson!r}")


@dataclass(frozen=True)
class GoldSpec:
    """The gold trace: 300 nm thick (paper); width and thin-film resistivity are our defaults.

    Thin evaporated gold has ~1.2x the bulk resistivity (2.44e-8 ohm m). A 20 um trace gives
    ~100 ohm per 4x4 segment, so 4 V on one port with the others grounded drives ~28 mA, the
    paper's limit: the 0-4 V range and the 27.5 mA limit bound the drive together, as on the bench.
    """

    thickness_nm: float = 300.0
    width_um: float = 20.0
    resistivity_ohm_m: float = 2.9e-8
    density_g_cm3: float = 19.3

    def __post_init__(self) -> None:
        _positive("au", thickness_nm=self.thickness_nm, width_um=self.width_um,
                  resistivity_ohm_m=self.resistivity_ohm_m, density_g_cm3=self.density_g_cm3)


@dataclass(frozen=True)
class SerpentineSpec:
    """Centre-line shape of one beam segment between two nodes (or a node and a port).

    The segment starts and ends with straight leads along the chord; in between, ``n_turns``
    semicircular turns of radius ``turn_radius_mm`` join legs perpendicular to the chord. The legs
    reach at most ``width_mm / 2`` from the chord (peak-to-peak width H of the centre line) and
    stay inside a diamond envelope of slope ``envelope_slope`` that starts at the ends of the
    segment, so that row and column serpentines never overlap near a crossing.
    """

    lead_mm: float = 0.3
    turn_radius_mm: float = 0.15
    n_turns: int = 9
    width_mm: float = 2.5
    envelope_slope: float = 1.0

    def __post_init__(self) -> None:
        _positive("serpentine", lead_mm=self.lead_mm, turn_radius_mm=self.turn_radius_mm,
                  width_mm=self.width_mm, envelope_slope=self.envelope_slope)
        if self.n_turns < 0:
            raise ConfigError(f"serpentine.n_turns must be >= 0, got {self.n_turns!r}")


@dataclass(frozen=True)
class GeometrySpec:
    """Mesh size: N rows x M columns over L x W (mm); ``patch_mm`` > 0 adds square node patches."""

    rows: int
    cols: int
    length_mm: float
    width_mm: float
    column_beams: bool = True
    patch_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ConfigError(f"sample.rows and sample.cols must be >= 1, got {self.rows}x{self.cols}")
        _positive("sample", length_mm=self.length_mm, width_mm=self.width_mm)
        if self.patch_mm < 0:
            raise ConfigError(f"sample.patch_mm must be >= 0, got {self.patch_mm!r}")


@dataclass(frozen=True)
class Beam:
    """One branch of the network / one rod segment, straight chord from ``a_mm`` to ``b_mm``."""

    name: str
    start: str
    end: str
    a_mm: tuple[float, float]
    b_mm: tuple[float, float]
    axis: str  # "row" (chord along +x) or "col" (chord along +y)


@dataclass(frozen=True)
class Sample:
    """A metasurface sample: geometry, serpentine shape and materials (a frozen, checked value)."""

    name: str
    sample: GeometrySpec
    serpentine: SerpentineSpec = field(default_factory=SerpentineSpec)
    pi: PolyimideSpec = field(default_factory=PolyimideSpec)
    au: GoldSpec = field(default_factory=GoldSpec)

    # ----- topology ---------------------------------------------------------------------------
    @property
    def n_rows(self) -> int:
        return self.sample.rows

    @property
    def n_cols(self) -> int:
        return self.sample.cols

    @property
    def length_mm(self) -> float:
        """L, the size used to normalise errors (e = du / L)."""
        return self.sample.length_mm

    @property
    def pitch_x_mm(self) -> float:
        return self.sample.length_mm / (self.n_cols + 1)

    @property
    def pitch_y_mm(self) -> float:
        return self.sample.width_mm / (self.n_rows + 1)

    @cached_property
    def node_names(self) -> tuple[str, ...]:
        return tuple(f"n{r}_{c}" for r in range(self.n_rows) for c in range(self.n_cols))

    @cached_property
    def node_xy_mm(self) -> NDArray[np.float64]:
        """(K, 2) node positions in the sample frame, row-major order."""
        xs = (np.arange(self.n_cols) - (self.n_cols - 1) / 2) * self.pitch_x_mm
        ys = (np.arange(self.n_rows) - (self.n_rows - 1) / 2) * self.pitch_y_mm
        return np.array([(x, y) for y in ys for x in xs], dtype=float)

    @cached_property
    def port_names(self) -> tuple[str, ...]:
        names = [f"W{r}" for r in range(self.n_rows)] + [f"E{r}" for r in range(self.n_rows)]
        if self.sample.column_beams:
            names += [f"S{c}" for c in range(self.n_cols)] + [f"N{c}" for c in range(self.n_cols)]
        return tuple(names)

    @cached_property
    def port_xy_mm(self) -> NDArray[np.float64]:
        """(P, 2) port (clamp) positions in the sample frame, in port order."""
        half_l, half_w = self.sample.length_mm / 2, self.sample.width_mm / 2
        ys = (np.arange(self.n_rows) - (self.n_rows - 1) / 2) * self.pitch_y_mm
        xs = (np.arange(self.n_cols) - (self.n_cols - 1) / 2) * self.pitch_x_mm
        pts = [(-half_l, y) for y in ys] + [(half_l, y) for y in ys]
        if self.sample.column_beams:
            pts += [(x, -half_w) for x in xs] + [(x, half_w) for x in xs]
        return np.array(pts, dtype=float)

    @property
    def n_ports(self) -> int:
        return len(self.port_names)

    @property
    def n_nodes(self) -> int:
        return len(self.node_names)

    def point_mm(self, name: str) -> tuple[float, float]:
        """Position of a node or port by name."""
        if name in self._node_index:
            x, y = self.node_xy_mm[self._node_index[name]]
        elif name in self._port_index:
            x, y = self.port_xy_mm[self._port_index[name]]
        else:
            raise ConfigError(f"sample {self.name}: no node or port named '{name}'")
        return float(x), float(y)

    @cached_property
    def _node_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.node_names)}

    @cached_property
    def _port_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.port_names)}

    def node_index(self, name: str) -> int:
        try:
            return self._node_index[name]
        except KeyError:
            raise ConfigError(
                f"sample {self.name}: no node '{name}'; nodes are {self.node_names[0]}..{self.node_names[-1]}"
            ) from None

    @cached_property
    def beams(self) -> tuple[Beam, ...]:
        """All beam segments: rows first (W->E), then columns (S->N)."""
        out: list[Beam] = []
        for r in range(self.n_rows):
            chain = [f"W{r}"] + [f"n{r}_{c}" for c in range(self.n_cols)] + [f"E{r}"]
            out += self._chain(f"row{r}", chain, "row")
        if self.sample.column_beams:
            for c in range(self.n_cols):
                chain = [f"S{c}"] + [f"n{r}_{c}" for r in range(self.n_rows)] + [f"N{c}"]
                out += self._chain(f"col{c}", chain, "col")
        return tuple(out)

    def _chain(self, prefix: str, chain: list[str], axis: str) -> list[Beam]:
        return [
            Beam(f"{prefix}.{k}", a, b, self.point_mm(a), self.point_mm(b), axis)
            for k, (a, b) in enumerate(itertools.pairwise(chain))
        ]

    def beam(self, name: str) -> Beam:
        for b in self.beams:
            if b.name == name:
                return b
        raise ConfigError(
            f"sample {self.name}: no beam '{name}'; beams are named row<r>.<k> and col<c>.<k>"
        )


def _preset(name: str, geometry: GeometrySpec, **serpentine: float) -> Sample:
    return Sample(name, geometry, SerpentineSpec(**serpentine))  # type: ignore[arg-type]


PRESETS: dict[str, Sample] = {
    "4x4": _preset("4x4", GeometrySpec(4, 4, 18.0, 18.0)),
    "8x8": _preset("8x8", GeometrySpec(8, 8, 22.4, 22.4), lead_mm=0.2, turn_radius_mm=0.13,
                   n_turns=7, width_mm=1.9),
    "2x2-nonlinear": _preset("2x2-nonlinear", GeometrySpec(2, 2, 25.0, 25.0), lead_mm=0.6,
                             turn_radius_mm=0.3, n_turns=2, width_mm=3.5, envelope_slope=0.6),
    "3x3-optical": _preset("3x3-optical", GeometrySpec(3, 3, 14.8, 14.8, patch_mm=2.0),
                           lead_mm=1.1, turn_radius_mm=0.15, n_turns=3, width_mm=2.0),
    "1x8-beams": _preset("1x8-beams", GeometrySpec(8, 1, 10.4, 20.6, column_beams=False),
                         lead_mm=0.3, turn_radius_mm=0.15, n_turns=11, width_mm=1.6),
}


def get_sample(name: str) -> Sample:
    """A preset by name; :class:`ConfigError` lists the valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown sample '{name}'; choose one of: {', '.join(PRESETS)}") from None
