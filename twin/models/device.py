"""The metasurface as MuJoCo 4 1D flex rods (MjSpec), the device apart from the scene.

Units mm-mg-ms (force mN, pressure kPa): SI fails to compile for a 7.5 um film. Each row and each
column is ONE continuous rod from port to port along the true serpentine centre line, with the
polyimide box section (``sectionsize`` = half-width, half-thickness; thin direction along z),
inextensible edges (``<edge equality="true"/>``) and both port edges clamped (``<pin>`` of the
first and last two points). Rows and columns are tied at every crossing by a ``connect``
constraint between the vertex of the row and the vertex of the column that sit on the node.
The row's node vertex bodies are the node bodies (markers attach there).

The rods' points are resampled from a centre-line polygon much finer than the rods
(``ARC_CHORD_PER_EDGE``), written with 12 decimals, and no vertex is left bent by less than
MuJoCo's straight threshold (``straighten_slight_bends``): so the rest shape is at rest at every
resolution (tested down to ds 0.0125 mm).

A cut beam splits its rod in two at the beam's middle (both halves stay clamped at their other
ends); an added mass is added to the vertex body nearest its position (with gravity on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from metatwin.core.geometry import beam_length_mm, resample, serpentine_centerline, to_sample_frame
from metatwin.core.samples import Sample
from metatwin.twin.statics.superelement import GRAVITY_MM_MS2, line_mass_mg_per_mm


@dataclass(frozen=True)
class RodPiece:
    """One flexcomp rod: its name, points (n+1, 3) mm, and per point the (beam index, arc
    fraction within that beam) it represents (for mapping the fast model onto it)."""

    name: str
    points: NDArray[np.float64]
    beam: NDArray[np.int64]
    frac: NDArray[np.float64]
    pinned_start: bool
    pinned_end: bool


@dataclass(frozen=True)
class DeviceLayout:
    """What the device builder made: rods, and per node the row vertex body (and column vertex)."""

    rods: tuple[RodPiece, ...]
    node_bodies: tuple[str, ...]
    node_col_bodies: tuple[str, ...]


def _chains(sample: Sample) -> list[tuple[str, list[int]]]:
    chains: dict[str, list[int]] = {}
    for i, b in enumerate(sample.beams):
        chains.setdefault(b.name.split(".")[0], []).append(i)
    return list(chains.items())


#: the polygon that stands for the serpentine's arcs before the rods are resampled from it has
#: chords of at most this fraction of the rods' edge length (a coarser one, 24 chords a turn, put
#: a rod of ds 0.0125 mm on straight chords with its bending concentrated in their corners)
ARC_CHORD_PER_EDGE = 1.0 / 32.0


def arc_points(sample: Sample, ds_mm: float) -> int:
    """Points of a semicircle of the serpentine's centre-line polygon for rods of edge ``ds_mm``."""
    chord = ARC_CHORD_PER_EDGE * ds_mm
    return max(24, 2 * math.ceil(math.pi * sample.serpentine.turn_radius_mm / chord / 2))


def rod_pieces(sample: Sample, ds_mm: float, cut: tuple[str, ...] = ()) -> list[RodPiece]:
    """Continuous rods for rows and columns, split in the middle of every cut beam."""
    out: list[RodPiece] = []
    for chain, beams in _chains(sample):
        pts: list[NDArray[np.float64]] = []
        bidx: list[NDArray[np.int64]] = []
        frac: list[NDArray[np.float64]] = []
        piece = 0
        start_pinned = True
        for bi in beams:
            beam = sample.beams[bi]
            line = serpentine_centerline(sample.serpentine, beam_length_mm(beam), arc_pts=arc_points(sample, ds_mm))
            local = resample(line, ds_mm)
            xy = to_sample_frame(beam, local)
            f = np.linspace(0.0, 1.0, len(xy))
            if beam.name in cut:
                m = len(xy) // 2
                pts.append(xy[: m + 1] if not pts else xy[1 : m + 1])
                bidx.append(np.full(len(pts[-1]), bi))
                frac.append(f[: m + 1] if len(pts[-1]) == m + 1 else f[1 : m + 1])
                out.append(_piece(f"{chain}_{piece}", pts, bidx, frac, start_pinned, False))
                piece += 1
                start_pinned = False
                pts, bidx, frac = [xy[m:]], [np.full(len(xy) - m, bi)], [f[m:]]
                continue
            sl = slice(0, None) if not pts else slice(1, None)
            pts.append(xy[sl])
            bidx.append(np.full(len(xy[sl]), bi))
            frac.append(f[sl])
        out.append(_piece(f"{chain}_{piece}" if piece else chain, pts, bidx, frac, start_pinned, True))
    return out


#: MuJoCo treats a rod vertex bent by less than this in ``qpos0`` as straight (rad; XML reference,
#: 1D flex bending)
STRAIGHT_BELOW_RAD = 1e-4


def _bends(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each point's turn (rad; 0 at the ends) of a planar polyline (atan2: exact near 0)."""
    e = np.diff(xy[:, :2], axis=0)
    cross = e[:-1, 0] * e[1:, 1] - e[:-1, 1] * e[1:, 0]
    return np.r_[0.0, np.abs(np.arctan2(cross, np.einsum("ij,ij->i", e[:-1], e[1:]))), 0.0]


def straighten_slight_bends(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """The points with every vertex that is bent by less than ``STRAIGHT_BELOW_RAD`` made straight.

    Such a vertex is where a straight piece begins just past an arc's end: its edge towards the
    arc runs almost along the straight. MuJoCo takes it as straight and holds it bent with the
    ribbon's in-plane stiffness, so the rest shape would not be at rest (1.8 mN at ds 0.025 mm on
    the 2x2). The neighbour on the arc side, which lies next to the arc's end, is moved onto the
    straight line (by the arc's sagitta over that short stretch, ~20 nm); it stays well bent."""
    out = np.array(xy, dtype=float)
    bends = _bends(out)
    for i in np.flatnonzero((bends > 1e-12) & (bends < 1.2 * STRAIGHT_BELOW_RAD)):
        if 1 <= i < len(out) - 1 and bends[i + 1] <= 1e-12:  # the straight runs ahead
            a, b, j = out[i + 1], out[i], i - 1
        elif 1 <= i < len(out) - 1 and bends[i - 1] <= 1e-12:  # behind
            a, b, j = out[i - 1], out[i], i + 1
        else:
            continue
        d = (b - a) / np.linalg.norm(b - a)
        out[j] = a + d * float(np.dot(out[j] - a, d))
    return out


def _piece(name: str, pts: list[NDArray[np.float64]], bidx: list[NDArray[np.int64]],
           frac: list[NDArray[np.float64]], p0: bool, p1: bool) -> RodPiece:
    xy = straighten_slight_bends(np.concatenate(pts))
    return RodPiece(name, np.c_[xy, np.zeros(len(xy))], np.concatenate(bidx), np.concatenate(frac), p0, p1)


def _rod_frame(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The quaternion (w, x, y, z) of a frame turned about z so that its x axis runs along the
    rod's first edge, and the rod's points in that frame.

    MuJoCo derives a rod's first material frame from the body that holds it: with the body axes
    of the world, a rod along x gets its first director along y (the box's width in the plane, as
    it should be) but a rod along y gets it along z, i.e. a column's ribbon stood on its edge,
    455x too stiff out of plane ((w/t)^2). In this frame every rod starts like a row."""
    t = points[1] - points[0]
    ang = float(np.arctan2(t[1], t[0]))
    c, s = np.cos(ang), np.sin(ang)
    local = np.c_[c * points[:, 0] + s * points[:, 1], -s * points[:, 0] + c * points[:, 1], points[:, 2]]
    return np.array([np.cos(ang / 2), 0.0, 0.0, np.sin(ang / 2)]), local


def device_xml(sample: Sample, ds_mm: float = 0.2, cut: tuple[str, ...] = (), timestep_ms: float = 0.1,
               damping: float = 0.0, gravity: bool = True,
               only_chains: tuple[str, ...] | None = None, mass_scale: float = 1.0) -> tuple[str, list[RodPiece]]:
    """MJCF text of the device (rods, clamps, crossing connects) and its rod pieces.

    ``only_chains`` (e.g. ``("row3",)``) keeps just those rows/columns (for single-beam references);
    ``mass_scale`` multiplies the rod mass (statics only: edge constraints stiffen with vertex mass,
    and the caller then applies gravity itself from the true mass).
    """
    pi = sample.pi
    hw, ht = pi.width_um / 2e3, pi.thickness_um / 2e3
    lam = line_mass_mg_per_mm(sample)
    rods = rod_pieces(sample, ds_mm, cut)
    if only_chains is not None:
        rods = [r for r in rods if r.name.split("_")[0] in only_chains]
    g = f"0 0 {-GRAVITY_MM_MS2 if gravity else 0.0}"
    parts = [
        '<mujoco model="metasurface">',
        '<compiler autolimits="true"/>',
        f'<option timestep="{timestep_ms}" integrator="discrete" solver="Newton" gravity="{g}"/>',
        "<worldbody>",
    ]
    for rod in rods:
        n = len(rod.points)
        length = float(np.linalg.norm(np.diff(rod.points, axis=0), axis=1).sum())
        pins = ([0, 1] if rod.pinned_start else []) + ([n - 2, n - 1] if rod.pinned_end else [])
        pin = f'<pin id="{" ".join(map(str, pins))}"/>' if pins else ""
        mass = lam * length * mass_scale
        quat, local = _rod_frame(rod.points)
        parts.append(f'<body name="{rod.name}_frame" quat="{" ".join(f"{v:.12g}" for v in quat)}">')
        parts.append(
            f'<flexcomp name="{rod.name}" type="direct" dim="1" rgba="0.85 0.6 0.2 1" mass="{mass:.9g}" '
            f'point="{" ".join(f"{v:.12f}" for v in local.ravel())}" '
            f'element="{" ".join(f"{i} {i + 1}" for i in range(n - 1))}">'
            '<edge equality="true"/>'
            f'<elasticity young="{pi.young_gpa * 1e6:.9g}" poisson="{pi.poisson}" section="box" '
            f'sectionsize="{hw:.6g} {ht:.6g}" damping="{damping}"/>'
            f'<contact contype="0" conaffinity="0"/>{pin}</flexcomp>'
        )
        parts.append("</body>")
    parts.append("</worldbody>")
    eq = []
    for _, row_b, col_b in nodes_on_rods(sample, rods):
        if col_b is not None:
            eq.append(f'<connect body1="{row_b}" body2="{col_b}" anchor="0 0 0"/>')
    if eq:
        parts += ["<equality>", *eq, "</equality>"]
    parts.append("</mujoco>")
    return "\n".join(parts), rods


def nodes_on_rods(sample: Sample, rods: list[RodPiece]) -> list[tuple[int, str, str | None]]:
    """(index in ``sample.node_names``, row vertex body, column vertex body or None) of every node
    that the given rods carry (all of them for a whole device, fewer with ``only_chains``)."""
    out = []
    for k, name in enumerate(sample.node_names):
        try:
            row_b, col_b = node_vertices(sample, rods, name)
        except RuntimeError:
            continue
        out.append((k, row_b, col_b))
    return out


def node_vertices(sample: Sample, rods: list[RodPiece], node: str) -> tuple[str, str | None]:
    """The body names of the row vertex (and the column vertex, if any) that sit on ``node``."""
    xy = np.array(sample.point_mm(node))
    found: list[str] = []
    for rod in rods:
        d = np.linalg.norm(rod.points[:, :2] - xy, axis=1)
        j = int(np.argmin(d))
        if d[j] < 1e-6:
            found.append(f"{rod.name}_{j}")
    if not found:
        raise RuntimeError(f"device: no rod vertex on node {node}")
    return found[0], (found[1] if len(found) > 1 else None)


def build_device(sample: Sample, ds_mm: float = 0.2, cut: tuple[str, ...] = (), **kw: float) -> tuple[
        mujoco.MjSpec, DeviceLayout]:
    """An MjSpec of the device and its layout (node bodies, rods)."""
    xml, rods = device_xml(sample, ds_mm, cut, **kw)  # type: ignore[arg-type]
    spec = mujoco.MjSpec.from_string(xml)
    rows, cols = zip(*(node_vertices(sample, rods, n) for n in sample.node_names), strict=True)
    layout = DeviceLayout(tuple(rods), tuple(rows), tuple(c or r for r, c in zip(rows, cols, strict=True)))
    return spec, layout
