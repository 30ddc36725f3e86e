"""Solvers that use the structure of spline problems."""

from .._term_linearisation import ClosedFormTerm, TermLinearisation
from .banded import (
    BlockBandedMatrix,
    block_banded_cholesky,
    block_banded_cholesky_ex,
    block_banded_solve,
    bordered_solve,
    bordered_solve_ex,
    schur_complement_ex,
)
from .covariance import GlobalCovariance, global_covariance, landmark_global_covariance, pose_standard_deviations
from .implicit import ImplicitGradientWarning, call_with_parameters, implicit_parameters, unrolled_gauss_newton
from .landmarks import LandmarkTerm, landmark_levenberg_marquardt
from .lbfgs import minimize_lbfgs
from .lm import LocalTrajectory, SolverResult, levenberg_marquardt

__all__ = [
    "BlockBandedMatrix",
    "block_banded_cholesky",
    "block_banded_solve",
    "bordered_solve",
    "bordered_solve_ex",
    "schur_complement_ex",
    "GlobalCovariance",
    "global_covariance",
    "landmark_global_covariance",
    "pose_standard_deviations",
    "block_banded_cholesky_ex",
    "LocalTrajectory",
    "SolverResult",
    "levenberg_marquardt",
    "LandmarkTerm",
    "landmark_levenberg_marquardt",
    "minimize_lbfgs",
    "implicit_parameters",
    "unrolled_gauss_newton",
    "call_with_parameters",
    "ImplicitGradientWarning",
    "ClosedFormTerm",
    "TermLinearisation",
]
