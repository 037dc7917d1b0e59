"""Node displacements from a stereo frame, measured against a flat reference frame (paper).

:func:`make_reference` finds the N x M node markers of the flat frame in both views (bright blobs,
ordered as the sample's nodes: image right = sample +x, image up = sample +y), triangulates them
and fits the sample frame to them: origin at the grid centre, x along the rows, z along the
normal towards the cameras. It refuses a reference whose grid is not the sample's (wrong
calibration, wrong sample, clutter) and keeps each node's template (the paper's
``matchTemplate`` registration).

:func:`measure` searches each node along the image of its normal line (±``dz_range_mm`` around
the reference, or ±``track_mm`` around a previous measurement), refines the match to sub-pixel,
triangulates and returns ``dz_mm`` in the sample frame. A node that is not found, found twice,
inconsistent between the views (large residual) or moved in plane beyond ``max_inplane_frac`` of
the pitch is invalid, with its reason; a frame whose median residual is large (swapped cameras,
wrong calibration) is invalid as a whole.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from metatwin.control.vision.calibration import StereoCalibration
from metatwin.control.vision.markers import (
    Candidate,
    Gray,
    cut_template,
    find_blobs,
    order_grid,
    search_segment,
    to_gray,
)
from metatwin.control.vision.stereo import fit_sample_frame, project, to_sample, triangulate
from metatwin.core.errors import MetatwinError
from metatwin.core.samples import Sample

Image = NDArray[np.uint8]
F64 = NDArray[np.float64]
VIEWS = ("left", "right")


@dataclass(frozen=True)
class MeasureParams:
    """Search and acceptance settings (mm, px, NCC score)."""

    dz_range_mm: float = 6.0  # searched out-of-plane range around the reference
    track_mm: float = 2.0  # searched range around a previous measurement
    max_inplane_frac: float = 0.3  # allowed in-plane motion, fraction of the node pitch
    min_score: float = 0.5  # normalised cross-correlation a match must reach
    max_residual_px: float = 1.0  # reprojection residual above which a node is inconsistent
    max_grid_scale_error: float = 0.03  # reference grid size vs the sample's, relative
    pad_over_disc: float = 2.3  # side of a marker's dark pad / its disc's diameter (twin markers)
    min_mass_ratio: float = 0.7  # centroid mass vs the reference's (depth-scaled), and its inverse: bounds
    max_score_drop: float = 0.1  # a match this far below the frame's median score: partly hidden


@dataclass(frozen=True, eq=False)
class Reference:
    """The flat frame: per-view node pixels (K, 2), marker radius (px) and templates; the nodes
    in left-camera coordinates (K, 3) mm; the sample frame (rotation (3, 3), origin (3,) mm) and
    the nodes in it (K, 3); per-node residual (K,) px; image size (w, h); per view, each marker's
    centroid mass (2, K) and depth from that camera (2, K) mm."""

    left_px: F64
    right_px: F64
    radius_px: tuple[float, float]
    templates: tuple[tuple[Gray, ...], tuple[Gray, ...]]
    xyz_cam_mm: F64
    frame_rot: F64
    frame_origin_mm: F64
    xyz_mm: F64
    residual_px: F64
    image_size: tuple[int, int]
    grid_scale: float
    px_per_mm: float
    mass: F64 = field(default_factory=lambda: np.zeros((2, 0)))
    depth_mm: F64 = field(default_factory=lambda: np.zeros((2, 0)))
    calibration_id: str = ""


@dataclass(frozen=True, eq=False)
class Measurement:
    """One measured frame. ``dz_mm`` (K,) out-of-plane displacement from the reference along the
    sample normal (NaN where invalid); ``xyz_mm`` (K, 3) node positions in the sample frame;
    ``valid`` (K,) bool; ``residual_px`` (K,) reprojection residual (NaN where not found);
    ``left_px``/``right_px`` (K, 2) found pixels (NaN where not found); ``reasons`` per node
    ("" when valid); ``frame_error`` explains a frame rejected as a whole, else ""; ``score``
    (2, K) each view's template match (normalised cross-correlation, 0 where not found)."""

    dz_mm: F64
    xyz_mm: F64
    valid: NDArray[np.bool_]
    residual_px: F64
    left_px: F64
    right_px: F64
    reasons: tuple[str, ...]
    frame_error: str = ""
    score: F64 = field(default_factory=lambda: np.zeros((2, 0)))

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))


def make_reference(
    left: Image, right: Image, cal: StereoCalibration, sample: Sample, params: MeasureParams | None = None
) -> Reference:
    """Build the reference from the flat frame (left, right: (H, W, 3) uint8 RGB)."""
    prm = params or MeasureParams()
    grays = _check_images(left, right, cal)
    k = sample.n_nodes
    px, radii, templates, masses = [], [], [], []
    for view, gray in zip(VIEWS, grays, strict=True):
        blobs = find_blobs(gray, k, view)
        pts = np.array([b.xy for b in blobs])
        idx = order_grid(pts, sample.n_rows, sample.n_cols, view)
        pts = pts[idx]
        r = float(np.median([b.radius_px for b in blobs]))
        px.append(pts)
        radii.append(r)
        masses.append(np.array([blobs[i].mass for i in idx]))
        templates.append(tuple(cut_template(gray, (float(x), float(y)), r) for x, y in pts))
    xyz, res = triangulate(cal, px[0], px[1])
    worst = float(np.median(res))
    if worst > prm.max_residual_px:
        raise MetatwinError(
            f"reference: median triangulation residual {worst:.2f} px exceeds {prm.max_residual_px} px; "
            "swapped cameras or wrong calibration?"
        )
    rot, origin, scale, q = fit_sample_frame(sample.node_xy_mm, xyz, cal.camera_centres_mm().mean(axis=0))
    if abs(scale - 1.0) > prm.max_grid_scale_error:
        raise MetatwinError(
            f"reference: the triangulated node grid is {scale:.3f}x the size of sample {sample.name}'s; "
            "wrong calibration or wrong sample?"
        )
    if float(rot[:, 2] @ (-origin)) <= 0:
        raise MetatwinError(
            "reference: the node grid is seen mirrored (normal away from the cameras); image right must "
            "be sample +x and image up sample +y"
        )
    flatness = float(np.max(np.abs(q[:, 2])))
    if flatness > 0.25 * min(sample.pitch_x_mm, sample.pitch_y_mm):
        raise MetatwinError(f"reference: nodes are {flatness:.2f} mm off their plane; is the reference flat?")
    if sample.n_cols > 1:
        steps = np.diff(px[0].reshape(sample.n_rows, sample.n_cols, 2), axis=1)
    else:
        steps = np.diff(px[0], axis=0)
    pitch_px = float(np.median(np.linalg.norm(steps, axis=-1)))
    pitch_mm = sample.pitch_x_mm if sample.n_cols > 1 else sample.pitch_y_mm
    return Reference(
        left_px=px[0], right_px=px[1], radius_px=(radii[0], radii[1]),
        templates=(templates[0], templates[1]), xyz_cam_mm=xyz, frame_rot=rot, frame_origin_mm=origin,
        xyz_mm=q, residual_px=res, image_size=cal.image_size, grid_scale=scale,
        px_per_mm=pitch_px / pitch_mm, mass=np.array(masses), depth_mm=camera_depths(cal, xyz),
        calibration_id=cal.fingerprint(),
    )


def measure(
    left: Image,
    right: Image,
    cal: StereoCalibration,
    ref: Reference,
    sample: Sample,
    previous: Measurement | None = None,
    params: MeasureParams | None = None,
) -> Measurement:
    """Measure node displacements of a frame (left, right: (H, W, 3) uint8 RGB) against ``ref``.

    ``previous`` (a measurement of a nearby state) narrows each valid node's search to
    ±``track_mm`` around it; otherwise the search spans ±``dz_range_mm`` around the reference.
    """
    prm = params or MeasureParams()
    grays = _check_images(left, right, cal)
    k = sample.n_nodes
    if len(ref.left_px) != k:
        raise MetatwinError(f"measure: reference has {len(ref.left_px)} nodes, sample {sample.name} has {k}")
    if ref.calibration_id and ref.calibration_id != cal.fingerprint():
        raise MetatwinError("measure: the reference was made with another calibration; rebuild it with this one")
    segments = _segments(cal, ref, prm, previous)
    pitch = min(sample.pitch_x_mm, sample.pitch_y_mm)
    allowance_px = prm.max_inplane_frac * pitch * ref.px_per_mm
    cands: list[list[list[Candidate]]] = [[], []]
    reasons = [""] * k
    for v, gray in enumerate(grays):
        for i in range(k):
            p0, p1 = segments[v][i]
            found_v, best = search_segment(
                gray, ref.templates[v][i], p0, p1, allowance_px, ref.radius_px[v], prm.min_score
            )
            cands[v].append(found_v)
            if not found_v and not reasons[i]:
                reasons[i] = f"{VIEWS[v]} view: marker not found (best match {best:.2f} < {prm.min_score})"
    pairs = [(i, a, b) for i in range(k) if not reasons[i]
             for a in range(len(cands[0][i])) for b in range(len(cands[1][i]))]
    found = np.full((2, k, 2), np.nan)
    xyz = np.full((k, 3), np.nan)
    residual = np.full(k, np.nan)
    score = np.zeros((2, k))
    mass = np.full((2, k), np.nan)
    if pairs:
        lp = np.array([cands[0][i][a].xy for i, a, _ in pairs])
        rp = np.array([cands[1][i][b].xy for i, _, b in pairs])
        pts, err = triangulate(cal, lp, rp)
        q = to_sample(ref.frame_rot, ref.frame_origin_mm, pts)
        node = np.array([i for i, _, _ in pairs])
        shift = np.linalg.norm(q[:, :2] - ref.xyz_mm[node, :2], axis=1)
        centre, half = _window(ref, prm, previous)
        # a left and a right match of different features can still triangulate consistently, at
        # another height: only pairings inside the searched range count
        inside = np.abs(q[:, 2] - centre[node, 2]) <= 1.05 * half[node]
        good = (err <= prm.max_residual_px) & (shift <= prm.max_inplane_frac * pitch) & inside
        good = _drop_claimed(node, lp, rp, good, q[:, 2], shift, 0.25 * pitch)
        for i in range(k):
            if reasons[i]:
                continue
            rows = np.flatnonzero(node == i)
            ok_rows = rows[good[rows]]
            far = shift[rows] > prm.max_inplane_frac * pitch
            pick = ok_rows[np.argmin(err[ok_rows])] if ok_rows.size else rows[np.argmin(err[rows] + 1e3 * far)]
            found[0, i], found[1, i] = lp[pick], rp[pick]
            xyz[i], residual[i] = q[pick], err[pick]
            _, a, b = pairs[pick]
            score[:, i] = cands[0][i][a].score, cands[1][i][b].score
            mass[:, i] = cands[0][i][a].mass, cands[1][i][b].mass
            if ok_rows.size > 1 and np.ptp(q[ok_rows, 2]) > 0.25 * pitch:
                reasons[i] = f"marker found twice (consistent matches {np.ptp(q[ok_rows, 2]):.2f} mm apart in dz)"
            elif not ok_rows.size and shift[pick] > prm.max_inplane_frac * pitch:
                reasons[i] = (f"moved {shift[pick]:.2f} mm in plane (limit {prm.max_inplane_frac * pitch:.2f} mm): "
                              "wrong match?")
            elif not ok_rows.size:
                reasons[i] = f"inconsistent between views (residual {err[pick]:.2f} px > {prm.max_residual_px})"
    reasons = _occlusions(cal, ref, prm, sample, xyz, found, mass, score, reasons)
    ok = np.isfinite(residual)
    frame_error = ""
    if ok.any() and float(np.nanmedian(residual)) > prm.max_residual_px:
        frame_error = (
            f"median residual {float(np.nanmedian(residual)):.2f} px exceeds {prm.max_residual_px} px: "
            "swapped cameras or wrong calibration?"
        )
    elif not ok.any():
        frame_error = "no node found in both views"
    valid = np.array([not r for r in reasons]) & (frame_error == "")
    dz = np.where(valid, xyz[:, 2] - ref.xyz_mm[:, 2], np.nan)
    if frame_error:
        reasons = [r or f"frame rejected: {frame_error}" for r in reasons]
    return Measurement(
        dz_mm=dz, xyz_mm=xyz, valid=valid, residual_px=residual, left_px=found[0], right_px=found[1],
        reasons=tuple(reasons), frame_error=frame_error, score=score,
    )


def camera_depths(cal: StereoCalibration, xyz_cam_mm: F64) -> F64:
    """(2, K) depth (mm, along each camera's optical axis) of (K, 3) left-camera points."""
    pts = np.asarray(xyz_cam_mm, float)
    right = pts @ cal.R.T + cal.T.reshape(1, 3)
    return np.vstack([pts[:, 2], right[:, 2]])


def _occlusions(
    cal: StereoCalibration, ref: Reference, prm: MeasureParams, sample: Sample, xyz: F64, found: F64,
    mass: F64, score: F64, reasons: list[str],
) -> list[str]:
    """Flag nodes whose disc is (partly) hidden in a view: behind the dark pad of a node nearer to
    that camera (predicted from the triangulated positions and the marker geometry); or by an
    unknown occluder, seen as a template match well below the frame's median, or a centroid mass
    (brightness x area) far from the reference marker's scaled to its depth. ``xyz`` (K, 3)
    sample frame mm, ``found`` (2, K, 2) px, ``mass`` (2, K), ``score`` (2, K); returns the
    updated reasons."""
    out = list(reasons)
    ok = np.isfinite(xyz[:, 0])
    if not ok.any():
        return out
    cam = np.where(ok[:, None], xyz, ref.xyz_mm) @ ref.frame_rot.T + ref.frame_origin_mm
    depth = camera_depths(cal, cam)
    for v in range(2):
        r = ref.radius_px[v] * ref.depth_mm[v] / depth[v]  # (K,) disc radius at each node's depth
        gap = np.abs(found[v][:, None, :] - found[v][None, :, :])  # (i, j, 2) px
        reach = prm.pad_over_disc * r[None, :] + 1.2 * r[:, None] + 1.0  # pad of j meets disc of i
        hit = (ok[:, None] & ok[None, :] & (depth[v][None, :] < depth[v][:, None])
               & np.all(gap < reach[..., None], axis=2))
        np.fill_diagonal(hit, False)
        ratio = mass[v] / (ref.mass[v] * (ref.depth_mm[v] / depth[v]) ** 2)
        typical = float(np.median(score[v][ok]))
        for i in np.flatnonzero(ok):
            if out[i]:
                continue
            if hit[i].any():
                j = int(np.flatnonzero(hit[i])[np.argmin(np.hypot(*gap[i, hit[i]].T))])
                out[i] = f"hidden behind {sample.node_names[j]} in the {VIEWS[v]} view"
            elif score[v][i] < typical - prm.max_score_drop:
                out[i] = (f"partly hidden or deformed in the {VIEWS[v]} view (match {score[v][i]:.2f}, "
                          f"median of the frame {typical:.2f})")
            elif not prm.min_mass_ratio <= ratio[i] <= 1.0 / prm.min_mass_ratio:
                out[i] = (f"partly hidden in the {VIEWS[v]} view (marker {ratio[i]:.0%} as bright as in "
                          "the reference)")
    return out


def _drop_claimed(
    node: NDArray[np.int64], lp: F64, rp: F64, good: NDArray[np.bool_], dz: F64, shift: F64, tol_mm: float
) -> NDArray[np.bool_]:
    """Resolve ghost correspondences (markers of two other nodes that happen to triangulate near
    this node's column): a node whose consistent pairs all agree (dz within ``tol_mm``) claims
    their markers; other nodes' pairs that use a claimed marker (within 1 px) are dropped.
    Repeats until stable.

    Nodes claim in order of their smallest in-plane shift (true pairs sit on their node's column,
    ghosts anywhere within the allowance). ``node`` (P,) node of each candidate pair, ``lp``/``rp``
    (P, 2) its pixels, ``good`` (P,) consistency, ``dz`` (P,) mm, ``shift`` (P,) in-plane shift
    (mm); returns the updated (P,) mask.
    """
    good = good.copy()
    settled: set[int] = set()
    changed = True
    while changed:
        changed = False
        nodes = [i for i in np.unique(node) if np.any((node == i) & good)]
        nodes.sort(key=lambda i: float(np.min(shift[(node == i) & good])))
        for i in nodes:
            rows = np.flatnonzero((node == i) & good)
            if int(i) in settled or rows.size == 0 or np.ptp(dz[rows]) > tol_mm:
                continue
            settled.add(int(i))
            others = np.flatnonzero((node != i) & good)
            for px in (lp, rp):
                used = px[rows]
                d = np.min(np.linalg.norm(px[others, None, :] - used[None, :, :], axis=2), axis=1)
                hit = others[d < 1.0]
                if hit.size:
                    good[hit] = False
                    changed = True
    return good


def _check_images(left: Image, right: Image, cal: StereoCalibration) -> tuple[Gray, Gray]:
    for name, img in (("left", left), ("right", right)):
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise MetatwinError(f"measure: {name} image must be (H, W[, 3]) uint8, got {img.shape} {img.dtype}")
        if (img.shape[1], img.shape[0]) != tuple(cal.image_size):
            raise MetatwinError(
                f"measure: {name} image is {img.shape[1]}x{img.shape[0]}, the calibration is for "
                f"{cal.image_size[0]}x{cal.image_size[1]}"
            )
    return to_gray(left), to_gray(right)


def _window(ref: Reference, prm: MeasureParams, previous: Measurement | None) -> tuple[F64, F64]:
    """Per node: the centre (K, 3) mm of its search along the normal and its half range (K,) mm."""
    centre = ref.xyz_mm.copy()
    half = np.full(len(centre), prm.dz_range_mm)
    if previous is not None and len(previous.valid) == len(centre):
        use = previous.valid
        centre[use] = previous.xyz_mm[use]
        half[use] = prm.track_mm
    return centre, half


def _segments(
    cal: StereoCalibration, ref: Reference, prm: MeasureParams, previous: Measurement | None
) -> list[list[tuple[F64, F64]]]:
    """Per view, per node: the image (p0, p1) px of the node's normal line over the search range."""
    centre, half = _window(ref, prm, previous)
    ends = []
    for sign in (-1.0, 1.0):
        q = centre + np.column_stack([np.zeros((len(centre), 2)), sign * half])
        cam = q @ ref.frame_rot.T + ref.frame_origin_mm
        ends.append(project(cal, cam))
    return [[(ends[0][v][i], ends[1][v][i]) for i in range(len(centre))] for v in range(2)]
