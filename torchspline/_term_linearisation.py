"""A term's residuals with their Jacobians in closed form, for the solvers' linearisation.

The solvers (:mod:`torchspline.solvers._system`) linearise a term by forward mode through its
operations, one tangent direction per spline output and per global parameter component. A term that
knows its Jacobians can return them instead (a :class:`ClosedFormTerm`); the solver then applies the
chain rule through the spline outputs' recorded Jacobians as it does for forward mode. The spline
outputs are those of one trajectory evaluation, flattened as the solver records them:
``[e, position, angular_velocity_body, velocity_world, angular_acceleration_body,
acceleration_world]`` up to the derivatives asked for (6, 12 or 18 numbers), with ``e`` the body-frame
rotation error, ``R = R_0 (I + [e]x)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import nn


def zero_unmasked(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``x`` ``(*M, ...)`` with the rows where ``mask`` ``(*M)`` is False zeroed (``torch.where``:
    whatever they held)."""
    return torch.where(mask.reshape(*mask.shape, *([1] * (x.ndim - mask.ndim))), x, torch.zeros_like(x))


def _keeper(mask: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda x: zero_unmasked(x, mask)


class TermLinearisation(NamedTuple):
    """Residuals and their first derivatives at the current state.

    Attributes:
        residual: ``(*B, M, d)``.
        d_outputs: ``(*B, M, d, k)``, with respect to the flattened spline outputs ``outputs`` of the
            row's query (the others' derivatives are zero).
        outputs: ``k`` indices into the flattened outputs.
        parameters: ``(parameter, (*B, M, d, *E))`` per parameter the residuals depend on other than
            through the query time, ``E`` the parameter's shape after the batch dims.
        query_time: ``(parameter, (*B, M, *E))``: the derivative of each row's query time (s).
    """

    residual: torch.Tensor
    d_outputs: torch.Tensor
    outputs: tuple[int, ...]
    parameters: list[tuple[nn.Parameter, torch.Tensor]]
    query_time: list[tuple[nn.Parameter, torch.Tensor]]

    def scaled(self, factor: torch.Tensor) -> TermLinearisation:
        """The linearisation of ``residual * factor`` for a constant ``factor`` ``(*B, M, d)`` (weights, masks)."""
        parameters = [(p, j * factor.reshape(*factor.shape, *([1] * (j.ndim - factor.ndim)))) for p, j in self.parameters]
        return self._replace(residual=self.residual * factor, d_outputs=self.d_outputs * factor.unsqueeze(-1), parameters=parameters)

    def masked(self, mask: torch.Tensor) -> TermLinearisation:
        """Rows where ``mask`` ``(*B, M)`` is False zeroed, values and derivatives (``torch.where``:
        whatever they held)."""

        keep = _keeper(mask)
        return self._replace(
            residual=keep(self.residual), d_outputs=keep(self.d_outputs), parameters=[(p, keep(j)) for p, j in self.parameters]
        )


class LandmarkLinearisation(NamedTuple):
    """A landmark term's residuals (:mod:`torchspline.solvers.landmarks`) and their first derivatives:
    each row reads the trajectory at two queries (its reference's and its own) and one inverse depth.

    Attributes:
        residual: ``(n, d)``.
        d_reference: ``(n, d, k)``, in the reference query's flattened outputs ``outputs``.
        d_observation: ``(n, d, k)``, in the row's own query's.
        outputs: ``k`` indices into the flattened outputs.
        d_depth: ``(n, d)``, in the row's inverse depth.
        parameters: ``(parameter, (n, d, *E))`` per parameter read other than through the query times.
        query_time: ``(parameter, (n, *E), (n, *E))``: the derivatives of the reference's and the row's
            query times (s).
    """

    residual: torch.Tensor
    d_reference: torch.Tensor
    d_observation: torch.Tensor
    outputs: tuple[int, ...]
    d_depth: torch.Tensor
    parameters: list[tuple[nn.Parameter, torch.Tensor]]
    query_time: list[tuple[nn.Parameter, torch.Tensor, torch.Tensor]]

    def masked(self, mask: torch.Tensor) -> LandmarkLinearisation:
        """Rows where ``mask`` ``(n,)`` is False zeroed, values and derivatives (as
        :meth:`TermLinearisation.masked`)."""
        keep = _keeper(mask)
        return self._replace(
            residual=keep(self.residual),
            d_reference=keep(self.d_reference),
            d_observation=keep(self.d_observation),
            d_depth=keep(self.d_depth),
            parameters=[(p, keep(j)) for p, j in self.parameters],
        )


class ClosedFormTerm:
    """A solver term (``term(objective, trajectory) -> (*B, M, d)``) with a closed-form linearisation.

    Args:
        residuals: the term itself.
        linearise: ``linearise(objective, trajectory) -> TermLinearisation | None``, evaluating the
            trajectory once (or, for a prior, not at all: no outputs, ``d_outputs`` ``(*B, M, d, 0)``);
            None where it has no closed form for the objective's configuration (the solver then uses
            forward mode).
    """

    def __init__(
        self,
        residuals: Callable[[nn.Module, object], torch.Tensor],
        linearise: Callable[[nn.Module, object], TermLinearisation | None],
    ) -> None:
        self.residuals = residuals
        self.linearise = linearise

    def __call__(self, objective: nn.Module, trajectory: object) -> torch.Tensor:
        return self.residuals(objective, trajectory)
