r"""First derivatives of a cumulative SE(3) spline's outputs at a query, in closed form.

For the solvers' linearisation (:mod:`torchspline.solvers._system`): at each query, the pose, body
angular velocity and acceleration and world velocity and acceleration, their derivatives with respect
to left increments ``delta_0 … delta_{N-1}`` of the ``N`` control poses the query reads, and their
derivatives with respect to the query time. Autodiff gives the same numbers (tests/test_spline.py
compares them), but one backward pass per output through the evaluation kernel costs 33 times the
evaluation itself and this about 10 times (measured at 16,000 queries: 985 and 288 ms against 30 ms,
``benchmarks/linearisation.py``). For float64 on the CPU without a graph,
:meth:`~torchspline.SE3Spline.local_jacobians` runs the same recurrences as a C loop instead
(:mod:`torchspline._native`, 5-10x faster); this function is the reference and the path for the rest.

The kernel's recurrences (:mod:`torchspline._kernels`, Sommer et al., CVPR 2020), with
:math:`A_j = \exp(\lambda_j d_j)`, body twist :math:`\xi_j = [\upsilon_j; \omega_j]`,
:math:`T_j = T_{j-1} A_j`,

.. math:: \xi_j = \mathrm{Ad}_{A_j^{-1}} \xi_{j-1} + \dot\lambda_j d_j, \qquad
          \dot\xi_j = \mathrm{Ad}_{A_j^{-1}} \dot\xi_{j-1} + \ddot\lambda_j d_j + \dot\lambda_j \mathrm{ad}_{\xi_j} d_j,

are differentiated along: a change :math:`D d_j` of a relative vector moves :math:`A_j` by the body
increment :math:`\eta_j = \lambda_j J_r(\lambda_j d_j)\, D d_j`, the pose by the body increment
:math:`\epsilon_j = \mathrm{Ad}_{A_j^{-1}} \epsilon_{j-1} + \eta_j` (starting from
:math:`\mathrm{Ad}_{T_s^{-1}} \delta_0` for the first control pose's increment), and
:math:`D(\mathrm{Ad}_{A_j^{-1}} x) = \mathrm{Ad}_{A_j^{-1}} D x + \mathrm{ad}_{\mathrm{Ad}_{A_j^{-1}} x}\, \eta_j`.
The relative vectors' own derivatives :math:`D d_j` with respect to the control poses' increments come
from :meth:`~torchspline.SE3Spline.relative_linearisation`. The time derivatives need one more
recurrence, for :math:`\ddot\xi_j`.
"""

from __future__ import annotations

import torch

from .lie import ad_se3, adjoint_se3_parts, exp_se3_parts, hat_so3, right_jacobian_se3


def _mv(matrix: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    return (matrix @ vector.unsqueeze(-1)).squeeze(-1)


def _adjoint_inverse(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``Ad(A^-1)`` ``(..., 6, 6)`` of ``A = (rotation (..., 3, 3), translation (..., 3))``: the adjoint of
    ``A^-1 = (R^T, -R^T t)``."""
    rotation_t = rotation.mT
    return adjoint_se3_parts(rotation_t, -_mv(rotation_t, translation))


def _widened(base: torch.Tensor, width: int, first: int, local: torch.Tensor) -> torch.Tensor:
    """``base`` ``(..., 6, w)`` zero-padded to ``width`` columns, with ``local`` ``(..., 6, c)`` added to
    columns ``first … first + c - 1``."""
    out = torch.nn.functional.pad(base, (0, width - base.shape[-1]))
    out[..., first : first + local.shape[-1]] += local
    return out


def se3_local_jacobians(
    rotation: torch.Tensor,
    position: torch.Tensor,
    relative: torch.Tensor,
    jacobian_earlier: torch.Tensor,
    jacobian_later: torch.Tensor,
    lam: list[torch.Tensor],
    dlam: list[torch.Tensor],
    ddlam: list[torch.Tensor],
    dddlam: list[torch.Tensor],
    derivatives: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Outputs and their first derivatives at queries of a cumulative SE(3) spline.

    Args:
        rotation: the first control pose's rotation at each query, ``(*Q, 3, 3)``.
        position: its position, ``(*Q, 3)``.
        relative: the blended vectors ``log(T_{s+j}^-1 T_{s+j+1})``, ``(*Q, N - 1, 6)``.
        jacobian_earlier: their derivatives with respect to the earlier pose's left increment, ``(*Q, N - 1, 6, 6)``.
        jacobian_later: and to the later one's, ``(*Q, N - 1, 6, 6)``.
        lam, dlam, ddlam, dddlam: the cumulative basis values ``1 … N-1`` and their first three time
            derivatives (per second), ``N - 1`` tensors ``(*Q,)`` each.
        derivatives: 0, 1 or 2, as for ``SE3Spline.evaluate``.

    Returns:
        ``(rotation (*Q, 3, 3), value (*Q, n), d_local (*Q, n, 6 N), d_time (*Q, n))`` with ``value``
        laid out as ``[e, position, angular_velocity_body, velocity_world, angular_acceleration_body,
        acceleration_world]`` up to ``derivatives`` (``n = 6, 12, 18``); ``e`` is the body-frame
        rotation error (zero: ``R = R_0 (I + [e]x)`` to first order), ``d_local`` the derivatives with
        respect to the ``N`` increments ``[upsilon, omega]``, ``d_time`` with respect to the time (s).
    """
    steps = relative.shape[-2]
    queries = rotation.shape[:-2]
    dtype, device = rotation.dtype, rotation.device
    # The derivatives with respect to the N increments are (*Q, 6, 6 N) matrices, but after step j
    # only the first 6 (j + 2) columns can be non-zero, and D d_j (so eta_j) has only the 12 columns of
    # increments j and j + 1: the products and sums below run on those columns alone (16,000 queries,
    # derivatives 2: 246 -> 198 ms against full width, the same hour).
    zeros6 = torch.zeros(*queries, 6, dtype=dtype, device=device)
    epsilon = _adjoint_inverse(rotation, position)  # columns of increment 0
    xi, dxi, ddxi = zeros6, zeros6, zeros6
    d_xi = d_dxi = torch.zeros(*queries, 6, 0, dtype=dtype, device=device)
    for j in range(steps):
        first, width = 6 * j, 6 * j + 12  # D d_j's columns, and the columns reached after this step
        d = relative[..., j, :]
        d_d = torch.cat([jacobian_earlier[..., j, :, :], jacobian_later[..., j, :, :]], -1)  # (*Q, 6, 12)
        step = lam[j].unsqueeze(-1) * d
        step_rotation, step_translation = exp_se3_parts(step)
        position = position + _mv(rotation, step_translation)
        rotation = rotation @ step_rotation
        inverse = _adjoint_inverse(step_rotation, step_translation)
        eta = lam[j][..., None, None] * (right_jacobian_se3(step) @ d_d)
        epsilon = _widened(inverse @ epsilon, width, first, eta)
        carried = _mv(inverse, xi)
        xi_new = carried + dlam[j].unsqueeze(-1) * d
        if derivatives >= 1:
            d_xi_new = _widened(inverse @ d_xi, width, first, ad_se3(carried) @ eta + dlam[j][..., None, None] * d_d)
            carried_dot = _mv(inverse, dxi)
            ad_xi_new = ad_se3(xi_new)
            dxi_new = carried_dot + ddlam[j].unsqueeze(-1) * d + dlam[j].unsqueeze(-1) * _mv(ad_xi_new, d)
            if derivatives >= 2:
                ad_d = ad_se3(d)
                local = ad_se3(carried_dot) @ eta + ddlam[j][..., None, None] * d_d + dlam[j][..., None, None] * (ad_xi_new @ d_d)
                d_dxi = _widened(inverse @ d_dxi, width, first, local) - dlam[j][..., None, None] * (ad_d @ d_xi_new)
                ddxi = (
                    _mv(inverse, ddxi)
                    - dlam[j].unsqueeze(-1) * _mv(ad_d, carried_dot)
                    + dddlam[j].unsqueeze(-1) * d
                    + ddlam[j].unsqueeze(-1) * _mv(ad_xi_new, d)
                    + dlam[j].unsqueeze(-1) * _mv(ad_se3(dxi_new), d)
                )
            d_xi, dxi = d_xi_new, dxi_new
        xi = xi_new

    v_body, omega = xi[..., :3], xi[..., 3:]
    e_local, p_local = epsilon[..., 3:, :], epsilon[..., :3, :]
    values = [torch.zeros_like(omega), position]
    d_local = [e_local, rotation @ p_local]
    d_time = [omega, _mv(rotation, v_body)]
    if derivatives >= 1:
        dv_body, domega = dxi[..., :3], dxi[..., 3:]
        u = torch.linalg.cross(omega, v_body) + dv_body  # R^T times the world acceleration
        values += [omega, _mv(rotation, v_body)]
        d_local += [d_xi[..., 3:, :], rotation @ (d_xi[..., :3, :] - hat_so3(v_body) @ e_local)]
        d_time += [domega, _mv(rotation, u)]
    if derivatives >= 2:
        ddv_body, ddomega = ddxi[..., :3], ddxi[..., 3:]
        u_dot = torch.linalg.cross(domega, v_body) + torch.linalg.cross(omega, dv_body) + ddv_body
        values += [domega, _mv(rotation, u)]
        d_local += [
            d_dxi[..., 3:, :],
            rotation @ (-hat_so3(u) @ e_local - hat_so3(v_body) @ d_xi[..., 3:, :] + hat_so3(omega) @ d_xi[..., :3, :] + d_dxi[..., :3, :]),
        ]
        d_time += [ddomega, _mv(rotation, torch.linalg.cross(omega, u) + u_dot)]
    return rotation, torch.cat(values, -1), torch.cat(d_local, -2), torch.cat(d_time, -1)
