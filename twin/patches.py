"""The node frames of a twin's state, and the poses of its node patches (pure numpy).

A node's frame is its position and its rotation from the flat reference: the mechanics models
carry each node's rotation as a rotation vector (rad) in their dof vector (the corotational
model's is exact for any angle, the superelements' a small rotation). On a sample with node
patches the row and the column share one rotation at every node
(:mod:`metatwin.twin.statics.patches`), which is the patch's; elsewhere the frame given here is the
row's rotation at the node. A patch lies on the gold face of the polyimide pad, its centre
``pi.thickness_um / 2 + au.thickness_nm`` above the ribbon's centre line along the patch normal.

Used by :meth:`metatwin.twin.backend.TwinBackend.node_frames` and ``patch_poses``, the rendered
patches (:mod:`metatwin.twin.models.optics_scene`) and the optics' ground truth.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from metatwin.core.samples import Sample

__all__ = ["node_rotation_dofs", "patch_offset_mm", "patch_poses", "rotation_matrices"]

F64 = NDArray[np.float64]


def node_rotation_dofs(model: Any) -> NDArray[np.int64]:
    """(K, 3) the dofs of each node's rotation vector in a mechanics model (``sample``, ``dof``
    (H, 12) per element [u_a, th_a, u_b, th_b], ``beam_of`` (H,)): the row beam's rotation at
    the node (the shared one where the crossing is bonded)."""
    sample: Sample = model.sample
    dof = np.asarray(model.dof)
    beam_of = np.asarray(model.beam_of)
    out = np.full((sample.n_nodes, 3), -1, dtype=np.int64)
    index = {n: k for k, n in enumerate(sample.node_names)}
    for bi, beam in enumerate(sample.beams):
        if beam.axis != "row":
            continue
        rows = np.flatnonzero(beam_of == bi)
        if beam.start in index and out[index[beam.start], 0] < 0:
            out[index[beam.start]] = dof[rows[0], 3:6]
        if beam.end in index and out[index[beam.end], 0] < 0:
            out[index[beam.end]] = dof[rows[-1], 9:12]
    if np.any(out < 0):
        raise ValueError(f"sample {sample.name}: a node carries no rotation dof")
    return out


def rotation_matrices(rotvec: F64) -> F64:
    """(n, 3, 3) rotation matrices of rotation vectors (n, 3) (rad), Rodrigues' formula."""
    phi = np.asarray(rotvec, dtype=float).reshape(-1, 3)
    theta = np.linalg.norm(phi, axis=1)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(theta) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(theta)) / safe**2)
    k = np.zeros((len(phi), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    return np.eye(3)[None] + a[:, None, None] * k + b[:, None, None] * (k @ k)


def patch_offset_mm(sample: Sample) -> float:
    """Height of a patch's gold face above the ribbon's centre line (mm)."""
    return 0.5 * sample.pi.thickness_um * 1e-3 + sample.au.thickness_nm * 1e-6


def patch_poses(sample: Sample, node_xyz_mm: F64, node_rot: F64) -> tuple[F64, F64]:
    """Centres (K, 3) (mm, sample frame) and rotations (K, 3, 3) of the node patches' gold faces
    for node positions ``node_xyz_mm`` (K, 3) and node rotations ``node_rot`` (K, 3, 3): a patch's
    axes are the node frame's (x along the row, y along the column, z its normal)."""
    rot = np.asarray(node_rot, dtype=float)
    centres = np.asarray(node_xyz_mm, dtype=float) + patch_offset_mm(sample) * rot[:, :, 2]
    return centres, rot
