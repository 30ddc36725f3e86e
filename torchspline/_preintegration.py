r"""IMU preintegration over a window of samples, for the truth-free initialisation (:mod:`~torchspline.fusion`).

From the window's first sample, the rotations ``R_0k`` by 4th-order Magnus steps and the single and
double integrals of the rotated specific force (:func:`_preintegrate`), and their values at any times
inside the window (:func:`_at_times`, the rays' exposure times). Everything that depends on the sample
and query times alone (the interpolation weights, the Gauss points, the Hermite basis) is computed
once, in :class:`_Samples` and :class:`_Queries`: the closed-form initialisation re-integrates the same
window at every Gauss-Newton step. :func:`_gyroscope_bias_jacobians` differentiates the scheme in the
gyroscope bias.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from . import _native
from .lie import exp_and_right_jacobian_so3, exp_so3, hat_so3


class _Lookup(NamedTuple):
    """Four-point Lagrange interpolation from sample times to query times, by the times alone: the samples
    used ``stencil`` int64 ``(*Q, 4)`` and their ``weights`` ``(*Q, 4)``. Computed once per window, since
    the closed form re-integrates on the same times at every Gauss-Newton step (the weights were half of
    that integration's time)."""

    stencil: torch.Tensor
    weights: torch.Tensor

    def __call__(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` ``(N, C)`` at the samples, interpolated: ``(*Q, C)``."""
        native = _native.lagrange4(self.stencil, self.weights, values)
        return (self.weights.unsqueeze(-1) * values[self.stencil]).sum(-2) if native is None else native


def _exp(omega: torch.Tensor) -> torch.Tensor:
    """:func:`~torchspline.lie.exp_so3` of ``omega`` ``(..., 3)``, by the C loop where it applies."""
    native = _native.so3_exp(omega, jacobian=False)
    return exp_so3(omega) if native is None else native[0]


def _exp_and_right_jacobian(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~torchspline.lie.exp_and_right_jacobian_so3` of ``omega`` ``(..., 3)``, by the C loop where it applies."""
    native = _native.so3_exp(omega, jacobian=True)
    return exp_and_right_jacobian_so3(omega) if native is None else native  # type: ignore[return-value]


def _cubic_lookup(t_nodes: torch.Tensor, t_query: torch.Tensor, interval: torch.Tensor) -> _Lookup:
    """The :class:`_Lookup` from samples at ``t_nodes`` ``(N,)`` to ``t_query`` ``(*Q,)``, which lie in the
    intervals ``[t_i, t_{i+1}]`` of ``interval`` ``(Q,)`` (broadcast against ``t_query``)."""
    first = (interval - 1).clamp(0, len(t_nodes) - 4)
    stencil = first.unsqueeze(-1) + torch.arange(4, device=first.device)  # (Q, 4)
    nodes = t_nodes[stencil]
    weights = torch.ones(*t_query.shape, 4, dtype=t_nodes.dtype, device=t_nodes.device)
    for j in range(4):
        for m in range(4):
            if m != j:
                weights[..., j] *= (t_query - nodes[..., m]) / (nodes[..., j] - nodes[..., m])
    return _Lookup(stencil.expand(weights.shape), weights)


def _prefix_products(matrices: torch.Tensor) -> torch.Tensor:
    """``P_k = M_0 M_1 ... M_k`` of ``matrices`` ``(N, 3, 3)``, ``(N, 3, 3)``, by doubling (Hillis and
    Steele): log2(N) batched products instead of N - 1 one after another. For 200 samples
    :func:`_preintegrate`, which every step of the closed-form initialisation repeats, took 1.67 ms
    with the loop and takes 1.23 ms. After the round with ``shift``, row k holds the product of the up
    to ``2 shift`` matrices ending at k. Where the C loops apply (:func:`torchspline._native.prefix_products3`),
    one product after another in C instead."""
    native = _native.prefix_products3(matrices)
    if native is not None:
        return native
    out, shift = matrices, 1
    while shift < len(out):
        out = torch.cat([out[:shift], out[:-shift] @ out[shift:]])
        shift *= 2
    return out


class _Samples(NamedTuple):
    """What :func:`_preintegrate` needs of the sample times ``t`` ``(N,)`` alone: the steps ``(N - 1,)``,
    each interval's two Gauss-Legendre points ``gauss`` ``(2, N - 1)`` and the :class:`_Lookup` to them."""

    t: torch.Tensor
    step: torch.Tensor
    gauss: torch.Tensor
    lookup: _Lookup


def _samples(t: torch.Tensor) -> _Samples:
    """The :class:`_Samples` of sample times ``t`` ``(N,)``, N >= 4."""
    step = t[1:] - t[:-1]
    offset = math.sqrt(3.0) / 6.0
    gauss = torch.stack([t[:-1] + (0.5 - offset) * step, t[:-1] + (0.5 + offset) * step])  # (2, N-1)
    return _Samples(t, step, gauss, _cubic_lookup(t, gauss, torch.arange(len(t) - 1, device=t.device)))


def _preintegrate(samples: _Samples, gyroscope: torch.Tensor, accelerometer: torch.Tensor):
    """``R_0k`` ``(N, 3, 3)`` and the double and single integrals of the rotated specific force,
    ``Δp_k`` and ``Δv_k`` ``(N, 3)``, from the first sample, by fourth-order schemes; ``gyroscope`` and
    ``accelerometer`` ``(N, 3)`` at the times of ``samples``.

    The rotation takes 4th-order Magnus steps (Iserles and Nørsett 1999) on the gyroscope interpolated to
    each interval's two Gauss-Legendre points; the rotated specific force is interpolated there too, and
    the 2-point Gauss rule integrates it once and twice (the kernel ``t_{k+1} - s``), so with 200 Hz
    samples the integration error stays in the micrometres over seconds.
    """
    rotation = _rotations(samples, gyroscope)
    position, velocity = _integrals(samples, (rotation @ accelerometer.unsqueeze(-1)).squeeze(-1))
    return rotation, position, velocity


def _rotations(samples: _Samples, gyroscope: torch.Tensor) -> torch.Tensor:
    """:func:`_preintegrate`'s ``R_0k`` ``(N, 3, 3)``."""
    t = samples.t
    magnus = _magnus_steps(samples, samples.lookup(gyroscope))
    return torch.cat([torch.eye(3, dtype=t.dtype, device=t.device).unsqueeze(0), _prefix_products(_exp(magnus))])


def _magnus_steps(samples: _Samples, omega: torch.Tensor) -> torch.Tensor:
    """The 4th-order Magnus steps ``(N - 1, 3)`` of :func:`_rotations` from the rates ``omega``
    ``(2, N - 1, 3)`` at each interval's two Gauss points."""
    h = samples.step.unsqueeze(-1)
    return 0.5 * h * (omega[0] + omega[1]) + (math.sqrt(3.0) / 12.0) * h * h * torch.linalg.cross(omega[0], omega[1])


def _integrals(samples: _Samples, force: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_preintegrate`'s double and single integrals of ``force`` ``(N, C)`` at the samples, ``(N, C)``
    each: linear in ``force``."""
    t, gauss = samples.t, samples.gauss
    h = samples.step.unsqueeze(-1)
    force_at = samples.lookup(force)
    dv = 0.5 * h * (force_at[0] + force_at[1])
    dp = 0.5 * h * ((t[1:] - gauss[0]).unsqueeze(-1) * force_at[0] + (t[1:] - gauss[1]).unsqueeze(-1) * force_at[1])
    zero = torch.zeros(1, force.shape[-1], dtype=t.dtype, device=t.device)
    velocity = torch.cat([zero, dv.cumsum(0)])
    position = torch.cat([zero, (dp + h * velocity[:-1]).cumsum(0)])
    return position, velocity


class _Queries(NamedTuple):
    """What :func:`_at_times` needs of query times ``(Q,)`` alone: the interval of samples each lies in
    ``(Q,)``, the time since its start ``s`` and its length ``h`` ``(Q, 1)``, the :class:`_Lookup` to the
    midpoints of ``[t_i, t]``, and the cubic Hermite basis ``(4, Q, 1)``."""

    interval: torch.Tensor
    s: torch.Tensor
    h: torch.Tensor
    midpoint: _Lookup
    hermite: torch.Tensor

    def select(self, index: torch.Tensor) -> _Queries:
        """The queries ``index`` (int64 ``(K,)``)."""
        midpoint = _Lookup(self.midpoint.stencil[index], self.midpoint.weights[index])
        return _Queries(self.interval[index], self.s[index], self.h[index], midpoint, self.hermite[:, index])


def _queries(t: torch.Tensor, t_query: torch.Tensor) -> _Queries:
    """The :class:`_Queries` of ``t_query`` ``(Q,)`` inside the span of sample times ``t`` ``(N,)``."""
    interval = (torch.searchsorted(t, t_query, right=True) - 1).clamp(0, len(t) - 2)
    start = t[interval]
    s = (t_query - start).unsqueeze(-1)
    h = (t[interval + 1] - start).unsqueeze(-1)
    u = s / h
    hermite = torch.stack([2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2])
    return _Queries(interval, s, h, _cubic_lookup(t, start + 0.5 * s.squeeze(-1), interval), hermite)


def _at_times(queries: _Queries, gyroscope, rotation, position, velocity):
    """``R_0(t)`` ``(Q, 3, 3)`` and ``Δp(t)`` ``(Q, 3)`` at the ``queries``' times: a midpoint rotation step
    from the sample before, and the cubic Hermite of ``Δp`` with slopes ``Δv`` (the samples' ``(N, 3)``
    ``gyroscope``, and their ``rotation``, ``position`` and ``velocity`` from :func:`_preintegrate`)."""
    return _rotations_at(queries, gyroscope, rotation), _hermite(queries, position, velocity)


def _rotations_at(queries: _Queries, gyroscope: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """:func:`_at_times`'s ``R_0(t)`` ``(Q, 3, 3)`` alone, from the samples' ``gyroscope`` ``(N, 3)`` and
    ``rotation`` ``(N, 3, 3)`` (:func:`_rotations`)."""
    return rotation[queries.interval] @ _exp(queries.midpoint(gyroscope) * queries.s)


def _hermite(queries: _Queries, position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """:func:`_at_times`'s cubic Hermite of ``position`` ``(N, C)`` with slopes ``velocity`` ``(N, C)``: ``(Q, C)``."""
    interval, h = queries.interval, queries.h
    native = _native.hermite(interval, queries.hermite, h, position, velocity)
    if native is not None:
        return native
    h00, h10, h01, h11 = queries.hermite
    return h00 * position[interval] + h10 * h * velocity[interval] + h01 * position[interval + 1] + h11 * h * velocity[interval + 1]


def _gyroscope_bias_jacobians(
    samples: _Samples, queries: _Queries, gyroscope: torch.Tensor, accelerometer: torch.Tensor, rotation: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The derivatives of :func:`_at_times`' ``R_0(t)`` and ``Δp(t)`` in the gyroscope bias :math:`b`
    (subtracted from the readings), of the discrete scheme as :func:`_preintegrate` computes it:
    ``(right (Q, 3, 3), position (Q, 3, 3))`` with :math:`R_0(t; b + \delta) \approx R_0(t) \exp(\mathrm{right}\,\delta)`
    and :math:`\Delta p(t; b + \delta) \approx \Delta p(t) + \mathrm{position}\,\delta`.

    ``gyroscope`` and ``accelerometer`` ``(N, 3)`` are the readings less their biases, ``rotation`` ``(N, 3, 3)``
    their :func:`_rotations`. The interpolation weights sum to one, so each Magnus step
    :math:`m_k = \tfrac h2 (\omega_1 + \omega_2) + \tfrac{\sqrt3}{12} h^2\, \omega_1 \times \omega_2` moves by
    :math:`\partial m_k / \partial b = -h I - \tfrac{\sqrt3}{12} h^2 [\omega_1 - \omega_2]_\times`. With
    :math:`A_k = J_r(m_k)\, \partial m_k / \partial b`, :math:`R_{0k} = \prod_{j<k} \exp(m_j)` moves by
    :math:`R_{0k} \exp(J_k \delta)`, :math:`J_k = R_{0k}^\top \sum_{j<k} R_{0,j+1} A_j` (a cumulative sum, not a
    recursion); the rotated force :math:`R_{0k} a_k` by :math:`-R_{0k} [a_k]_\times J_k`, which the integrals and
    the Hermite carry linearly; and a query's :math:`R_{0i} \exp(\omega_m s)` by
    :math:`J = \exp(\omega_m s)^\top J_i - s\, J_r(\omega_m s)`. This replaced central differences of six
    re-integrations per Gauss-Newton step of the closed-form initialisation (docs/benchmarks.md).
    """
    omega = samples.lookup(gyroscope)  # (2, N-1, 3)
    h = samples.step[:, None, None]
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    d_magnus = -h * eye - (math.sqrt(3.0) / 12.0) * h * h * hat_so3(omega[0] - omega[1])
    steps = _exp_and_right_jacobian(_magnus_steps(samples, omega))[1] @ d_magnus  # (N-1, 3, 3)
    summed = torch.cat([torch.zeros_like(eye).unsqueeze(0), (rotation[1:] @ steps).cumsum(0)])
    right = rotation.mT @ summed  # (N, 3, 3)
    d_force = -(rotation @ hat_so3(accelerometer)) @ right
    d_position, d_velocity = _integrals(samples, d_force.flatten(-2))
    phi = queries.midpoint(gyroscope) * queries.s  # (Q, 3)
    step, step_jacobian = _exp_and_right_jacobian(phi)
    right_query = step.mT @ right[queries.interval] - queries.s.unsqueeze(-1) * step_jacobian
    return right_query, _hermite(queries, d_position, d_velocity).unflatten(-1, (3, 3))
