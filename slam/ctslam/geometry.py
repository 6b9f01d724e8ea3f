"""The linearisation shared by the metascan LUM and the semi-rigid step.

A pose update is a small *global* motion ``delta = (d, w)`` (6,): translation d (m) and rotation
vector w (rad) about the origin of the (re-centred) world frame, applied on the left,

    p' = exp([w]x) p + d,        T' = G(delta) @ T,

so poses stay rotation matrices (no Euler angles, no singularity). To first order
``p' = p + M(p) @ delta`` with

    M(p) = [ I3 | -[p]x ]  (3, 6),        M(p) @ (d, w) = d + w x p.

This is Borrmann et al. (2008)'s M(p) with the rotation columns in x, y, z order instead of
their x, z, y. For a point pair (a from pose A, b from pose B) with Z = a - b and midpoint
u = (a + b) / 2 the residual after the updates is, to first order,
``Z + M(u) (delta_A - delta_B)``; the midpoint makes the gradient exact (Z x Z = 0) and the
6x6 blocks symmetric. The sums over pairs are closed-form in the moments of u and Z
(:func:`pair_moments`), computed with bincount over groups, never a Python loop over pairs.
"""

from __future__ import annotations

import numpy as np

from slam import se3
from slam.se3 import cross, skew  # noqa: F401  (the shared helpers, used as geo.cross / geo.skew)


def point_jacobian(p: np.ndarray) -> np.ndarray:
    """M(p) (..., 3, 6): derivative of G(delta) p with respect to delta at delta = 0."""
    p = np.asarray(p, dtype=float)
    M = np.zeros(p.shape[:-1] + (3, 6))
    M[..., :, :3] = np.eye(3)
    M[..., :, 3:] = -skew(p)
    return M


def motion_matrix(delta: np.ndarray) -> np.ndarray:
    """G(delta) (..., 4, 4) for global motions delta (..., 6) = (d, w): p -> exp([w]x) p + d."""
    delta = np.asarray(delta, dtype=float)
    R = se3.R_from_rotvec(delta[..., 3:])
    return se3.make_T(R, delta[..., :3])


def apply_motion(delta: np.ndarray, T: np.ndarray) -> np.ndarray:
    """G(delta_i) @ T_i for stacks delta (N, 6), T (N, 4, 4)."""
    return np.einsum("nij,njk->nik", motion_matrix(delta), T)


def adjoint_inv(T: np.ndarray) -> np.ndarray:
    """(N, 6, 6) matrices A with T^-1 G(delta) T = exp(A delta) to first order.

    A global motion (d, w) seen from the frame of T = (R, t) is the local twist
    (R^T (d + w x t), R^T w): translation first, like delta.
    """
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = Rt
    A[..., :3, 3:] = -Rt @ skew(t)
    A[..., 3:, 3:] = Rt
    return A


def log_rel(T: np.ndarray) -> np.ndarray:
    """(N, 6) (translation, rotation vector) of rigid transforms (N, 4, 4), a first-order log."""
    return np.concatenate([T[..., :3, 3], se3.rotvec_from_R(T[..., :3, :3])], axis=-1)


# --- pair moments -------------------------------------------------------------------------------

N_MOMENTS = 17
"""Per-pair quantities summed per group: 1, u (3), u u^T (6 unique), Z (3), u x Z (3), Z.Z."""


def pair_moments(u: np.ndarray, Z: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """(P, 17) per-pair summands (weighted by w) from midpoints u (P, 3) and differences Z (P, 3)."""
    P = len(u)
    w = np.ones(P) if w is None else np.asarray(w, dtype=float)
    m = np.empty((P, N_MOMENTS))
    m[:, 0] = 1.0
    m[:, 1:4] = u
    x, y, z = u[:, 0], u[:, 1], u[:, 2]
    m[:, 4] = x * x
    m[:, 5] = y * y
    m[:, 6] = z * z
    m[:, 7] = x * y
    m[:, 8] = x * z
    m[:, 9] = y * z
    m[:, 10:13] = Z
    m[:, 13:16] = cross(u, Z)
    m[:, 16] = np.einsum("pi,pi->p", Z, Z)
    return m * w[:, None]


def group_sums(groups: np.ndarray, values: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups, C) column sums of values (P, C) per group id (P,), by bincount."""
    out = np.empty((n_groups, values.shape[1]))
    for c in range(values.shape[1]):  # a loop over the 17 moment columns, not over pairs
        out[:, c] = np.bincount(groups, weights=values[:, c], minlength=n_groups)
    return out


def moments_to_normal(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From summed moments (G, 17): H = sum M(u)^T M(u) (G, 6, 6), g = sum M(u)^T Z (G, 6) and
    sum Z.Z (G,).

    M^T M = [[m I, -[S]x], [[S]x, sum(|u|^2) I - sum u u^T]] with S = sum u, and
    M^T Z = (sum Z, sum u x Z).
    """
    G = len(S)
    m = S[:, 0]
    Su = S[:, 1:4]
    xx, yy, zz, xy, xz, yz = (S[:, i] for i in range(4, 10))
    H = np.zeros((G, 6, 6))
    H[:, 0, 0] = H[:, 1, 1] = H[:, 2, 2] = m
    K = skew(Su)
    H[:, :3, 3:] = -K
    H[:, 3:, :3] = K
    H[:, 3, 3] = yy + zz
    H[:, 4, 4] = xx + zz
    H[:, 5, 5] = xx + yy
    H[:, 3, 4] = H[:, 4, 3] = -xy
    H[:, 3, 5] = H[:, 5, 3] = -xz
    H[:, 4, 5] = H[:, 5, 4] = -yz
    g = np.concatenate([S[:, 10:13], S[:, 13:16]], axis=1)
    return H, g, S[:, 16]


# --- point-to-plane ------------------------------------------------------------------------------

N_PLANE = 29
"""Per-pair summands of the point-to-plane metric: J J^T (21 upper entries), J e (6), e^2, 1."""
_IU = np.triu_indices(6)


def plane_summands(u: np.ndarray, Z: np.ndarray, n: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """(P, 29) summands of the point-to-plane residual e = n.(Z + M(u) (delta_A - delta_B)).

    n (P, 3) unit normals of the target points. The residual's gradient is J = M(u)^T n =
    (n, u x n); H = sum J J^T, g = sum J e with e = n.Z. (The normal turns with its pose too;
    that term is of second order because n.Z is small at the solution.)
    """
    J = np.concatenate([n, cross(u, n)], axis=1)
    e = np.einsum("pi,pi->p", n, Z)
    P = len(u)
    out = np.empty((P, N_PLANE))
    out[:, :21] = (J[:, :, None] * J[:, None, :])[:, _IU[0], _IU[1]]
    out[:, 21:27] = J * e[:, None]
    out[:, 27] = e * e
    out[:, 28] = 1.0
    if w is not None:
        out *= np.asarray(w, dtype=float)[:, None]
    return out


def plane_to_normal(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H (G, 6, 6), g (G, 6) and sum e^2 (G,) from summed point-to-plane summands (G, 29)."""
    G = len(S)
    H = np.zeros((G, 6, 6))
    H[:, _IU[0], _IU[1]] = S[:, :21]
    H = H + np.swapaxes(H, 1, 2) - H * np.eye(6)[None]
    return H, S[:, 21:27].copy(), S[:, 27].copy()


def summands(metric: str, u: np.ndarray, Z: np.ndarray, n: np.ndarray | None, w=None) -> np.ndarray:
    """Per-pair summands for ``metric`` "point" (paper, Eq. 2) or "plane" (needs normals n)."""
    if metric == "point":
        return pair_moments(u, Z, w)
    return plane_summands(u, Z, n, w)


def to_normal(metric: str, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, g, sum of squared residuals) from summed summands of ``metric``."""
    return moments_to_normal(S) if metric == "point" else plane_to_normal(S)


def residual_dof(metric: str, m: np.ndarray) -> np.ndarray:
    """Degrees of freedom of an edge's residual with m pairs: 2 m - 3 for point pairs (as
    Borrmann et al. 2008 count them) or m - 6 for scalar point-to-plane residuals."""
    return np.maximum(2 * m - 3, 1) if metric == "point" else np.maximum(m - 6, 1)
