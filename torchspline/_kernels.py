"""The per-query work of spline evaluation, as one pure function of tensors.

From normalised time ``x = (t - t0) / dt`` to pose and derivatives: segment lookup, basis polynomials,
the gather of control data and the product and derivative recurrences, all elementwise on components
(:mod:`torchspline._soa`). With no data-dependent Python branching, the same function runs eagerly or
under torch.compile (:class:`torchspline.compiled_kernels`), where it becomes a single loop over queries.

The derivative recurrences are those of Sommer, Usenko, Schubert, Demmel, Cremers, "Efficient
Derivative Computation for Cumulative B-Splines on Lie Groups", CVPR 2020:

    w_j  = Ad(A_j^-1) w_{j-1} + dlambda_j d_j
    dw_j = Ad(A_j^-1) dw_{j-1} + ddlambda_j d_j + dlambda_j [w_j, d_j]

with A_j = exp(lambda_j d_j) and w_0 = dw_0 = 0: O(order) work per query.
"""

from __future__ import annotations

import math

import torch

from . import _soa
from ._soa import Mat3, Vec3
from ._validation import broadcast_shapes
from .basis import Rows, basis_polynomials

Outputs = tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]


def gather(data: torch.Tensor, index: torch.Tensor, trailing: int) -> torch.Tensor:
    """``data[..., index, *E]`` with broadcasting of the leading dims.

    Args:
        data: ``(*B, K, *E)`` with ``len(E) == trailing``.
        index: int64, ``(*Bt, M)``.

    Returns:
        ``(*broadcast(B, Bt), M, *E)``.
    """
    batch_data = data.shape[: data.ndim - 1 - trailing]
    batch = broadcast_shapes(batch_data, index.shape[:-1])
    knots, tail = data.shape[len(batch_data)], data.shape[len(batch_data) + 1 :]
    # One index_select on the data's own rows, each index moved to its batch element's block (the
    # offsets broadcast, the data is never expanded: expanded, an unbatched spline was copied once per
    # row of a (512, 32) query). torch.take_along_dim guarded K under torch.compile, so that every number
    # of control poses compiled a graph of its own (93 s each through inductor on the 2-core VM) until
    # dynamo's recompile limit sent the rest to eager.
    rows = data.reshape(-1, *tail)
    offset = (torch.arange(math.prod(batch_data), device=index.device) * knots).reshape(*batch_data, 1)
    flat = (index + offset).expand(*batch, index.shape[-1]).reshape(-1)
    return rows.index_select(0, flat).reshape(*batch, index.shape[-1], *tail)


def locate(x: torch.Tensor, num_segments: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Segment index (int64) and local time u (float64) of normalised times ``x`` in ``[0, num_segments]``;
    ``x == num_segments`` falls in the last segment at ``u = 1``."""
    segment = x.floor().clamp(0, num_segments - 1)
    return segment.to(torch.int64), x - segment


def _adjoint_inverse(rotation: Mat3, translation: Vec3, v: Vec3, w: Vec3) -> tuple[Vec3, Vec3]:
    # Ad(A^-1) [v; w] = [R^T (v - t x w); R^T w] for A = (R, t).
    return _soa.mat_t_vec(rotation, _soa.sub(v, _soa.cross(translation, w))), _soa.mat_t_vec(rotation, w)


def _components(x: torch.Tensor, rows: Rows, num_segments: int, dt: float, derivatives: int, dtype: torch.dtype):
    segment, u64 = locate(x, num_segments)
    u = u64.to(dtype)
    lam = basis_polynomials(u, rows, 0)
    dlam = [b * (1.0 / dt) for b in basis_polynomials(u, rows, 1)] if derivatives >= 1 else None
    ddlam = [b * (1.0 / dt**2) for b in basis_polynomials(u, rows, 2)] if derivatives >= 2 else None
    return segment, lam, dlam, ddlam


def _pose(rotation: Mat3, position: Vec3) -> torch.Tensor:
    zero = torch.zeros_like(position[0])
    one = torch.ones_like(position[0])
    r = rotation
    entries = (r[0], r[1], r[2], position[0], r[3], r[4], r[5], position[1], r[6], r[7], r[8], position[2], zero, zero, zero, one)
    return torch.stack(entries, dim=-1).unflatten(-1, (4, 4))


def evaluate_lie(
    kind: str,
    x: torch.Tensor,
    rotation_k: torch.Tensor,
    position_k: torch.Tensor,
    relative_k: torch.Tensor,
    rows: Rows,
    dt: float,
    derivatives: int,
) -> Outputs:
    """Evaluate an SE(3) (``kind="se3"``) or split SO(3)×R³ (``kind="split"``) cumulative spline.

    Args:
        kind: ``"se3"`` or ``"split"``.
        x: normalised times ``(t - t0) / dt`` in ``[0, K - N + 1]``, float64, ``(*Bt, M)``.
        rotation_k: control rotations, ``(*B, K, 3, 3)``.
        position_k: control positions, ``(*B, K, 3)``.
        relative_k: ``(*B, K - 1, 6)``: for se3 ``log(T_{k-1}^-1 T_k)``, for split
            ``[p_k - p_{k-1}, log(R_{k-1}^T R_k)]``.
        rows: the cumulative blending matrix as nested tuples, ``N`` rows.
        dt: knot spacing in seconds.
        derivatives: 0, 1 or 2.

    Returns:
        pose ``(..., M, 4, 4)``; angular velocity and acceleration (body), velocity and acceleration
        (world), each ``(..., M, 3)`` or None when not asked.
    """
    order = len(rows)
    num_segments = rotation_k.shape[-3] - order + 1
    segment, lam, dlam, ddlam = _components(x, rows, num_segments, dt, derivatives, rotation_k.dtype)
    rotation = _soa.unbind_mat(gather(rotation_k, segment, 2))
    position = _soa.unbind_vec(gather(position_k, segment, 1))
    rel = [gather(relative_k, segment + j, 1).unbind(-1) for j in range(order - 1)]
    if kind == "se3":
        return _se3(rotation, position, rel, lam, dlam, ddlam)
    return _split(rotation, position, rel, lam, dlam, ddlam)


def _se3(rotation: Mat3, position: Vec3, rel, lam, dlam, ddlam) -> Outputs:
    v = w = dv = dw = None
    for j, d in enumerate(rel):
        d_v, d_w = d[:3], d[3:]
        step_rot, step_trans = _soa.exp_se3(_soa.scale(lam[j], d_v), _soa.scale(lam[j], d_w))
        position = _soa.add(position, _soa.matvec(rotation, step_trans))
        rotation = _soa.matmul(rotation, step_rot)
        if dlam is None:
            continue
        if v is None:
            v, w = _soa.scale(dlam[j], d_v), _soa.scale(dlam[j], d_w)
        else:
            v, w = _adjoint_inverse(step_rot, step_trans, v, w)
            v, w = _soa.axpy(dlam[j], d_v, v), _soa.axpy(dlam[j], d_w, w)
        if ddlam is None:
            continue
        # [w_j, d_j] with the updated twist (Sommer et al.); ad([v; w]) [a; b] = [w x a + v x b; w x b].
        bracket_v = _soa.add(_soa.cross(w, d_v), _soa.cross(v, d_w))
        bracket_w = _soa.cross(w, d_w)
        inc_v = _soa.axpy(ddlam[j], d_v, _soa.scale(dlam[j], bracket_v))
        inc_w = _soa.axpy(ddlam[j], d_w, _soa.scale(dlam[j], bracket_w))
        if dv is None:
            dv, dw = inc_v, inc_w
        else:
            dv, dw = _adjoint_inverse(step_rot, step_trans, dv, dw)
            dv, dw = _soa.add(dv, inc_v), _soa.add(dw, inc_w)
    pose = _pose(rotation, position)
    if v is None:
        return pose, None, None, None, None
    velocity_world = _soa.stack_vec(_soa.matvec(rotation, v))
    if dv is None:
        return pose, _soa.stack_vec(w), None, velocity_world, None
    # d/dt (R v) = R (w x v + dv/dt)
    acceleration_world = _soa.stack_vec(_soa.matvec(rotation, _soa.add(_soa.cross(w, v), dv)))
    return pose, _soa.stack_vec(w), _soa.stack_vec(dw), velocity_world, acceleration_world


def _split(rotation: Mat3, position: Vec3, rel, lam, dlam, ddlam) -> Outputs:
    w = dw = velocity = acceleration = None
    for j, d in enumerate(rel):
        d_p, d_phi = d[:3], d[3:]
        step_rot = _soa.exp_so3(_soa.scale(lam[j], d_phi))
        rotation = _soa.matmul(rotation, step_rot)
        position = _soa.axpy(lam[j], d_p, position)
        if dlam is None:
            continue
        if w is None:
            w, velocity = _soa.scale(dlam[j], d_phi), _soa.scale(dlam[j], d_p)
        else:
            w = _soa.axpy(dlam[j], d_phi, _soa.mat_t_vec(step_rot, w))
            velocity = _soa.axpy(dlam[j], d_p, velocity)
        if ddlam is None:
            continue
        inc = _soa.axpy(ddlam[j], d_phi, _soa.scale(dlam[j], _soa.cross(w, d_phi)))
        if dw is None:
            dw, acceleration = inc, _soa.scale(ddlam[j], d_p)
        else:
            dw = _soa.add(_soa.mat_t_vec(step_rot, dw), inc)
            acceleration = _soa.axpy(ddlam[j], d_p, acceleration)
    pose = _pose(rotation, position)
    stack = [None if a is None else _soa.stack_vec(a) for a in (w, dw, velocity, acceleration)]
    return pose, stack[0], stack[1], stack[2], stack[3]


def evaluate_rd(
    x: torch.Tensor, points: torch.Tensor, rows: Rows, dt: float, derivatives: int
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Evaluate a Euclidean B-spline.

    Args:
        x: normalised times, float64, ``(*Bt, M)``.
        points: control points, ``(*B, K, D)``.
        rows: the ordinary (non-cumulative) blending matrix, ``N`` rows.
        dt: knot spacing in seconds.
        derivatives: 0, 1 or 2.

    Returns:
        Value and asked derivatives, each ``(..., M, D)``.
    """
    order = len(rows)
    segment, u64 = locate(x, points.shape[-2] - order + 1)
    u = u64.to(points.dtype)
    local = [gather(points, segment + j, 1) for j in range(order)]
    out: list[torch.Tensor | None] = []
    for k in range(3):
        if k > derivatives:
            out.append(None)
            continue
        weights = basis_polynomials(u, rows, k, first=0)
        total = sum(w.unsqueeze(-1) * c for w, c in zip(weights, local))
        out.append(total * (1.0 / dt**k))  # type: ignore[operator]
    return out[0], out[1], out[2]  # type: ignore[return-value]
