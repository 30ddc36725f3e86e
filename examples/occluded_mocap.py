"""Shared by the learning examples: an IMU and an occluded motion-capture trajectory, fitted in one batched solve.

Each sequence is a simulated rigid body (:func:`torchspline.sim.mocap_scenario`) tracked by 10 Hz
motion capture with 5 mm / 5 mrad noise that loses the body for 1.5 s twice; a 200 Hz IMU on it, whose
accelerometer bias drifts, carries the trajectory through the gaps. The fit is a batched
Levenberg-Marquardt over every sequence's SE(3) spline (0.1 s knots), gyroscope bias (constant),
accelerometer bias (a 1 s spline with a random-walk prior) and gravity direction; the IMU's extrinsic
and clock offset are taken as calibrated (the simulation's). The *trajectory error* of a sequence is
the RMS distance, in the gaps, between the fitted and the true positions at 100 Hz.

Not an example itself: ``tune_hyperparameters.py`` and ``learned_imu_correction.py`` import it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from torchspline import ConstantBias, Gravity, ImuModel, RdSpline, SE3Spline, SplineBias
from torchspline.fit import fit_pose_spline
from torchspline.imu import STANDARD_GRAVITY
from torchspline.residuals import pose_term
from torchspline.sim import mocap_scenario
from torchspline.solvers import ClosedFormTerm

F64 = torch.float64
DURATION_S = 10.0
KNOT_SPACING_S = 0.1
POSITION_SIGMA_M = 5e-3
ROTATION_SIGMA_RAD = 5e-3
GAP_S = 1.5


@dataclass
class Sequences:
    """``B`` sequences on common time grids (shapes in brackets).

    Attributes:
        t_poses: mocap times (P,), s.
        poses: mocap ``T_world_body`` (B, P, 4, 4), noisy.
        visible: (B, P) bool, False in the gaps.
        t_imu: IMU times (B, M), IMU clock, s.
        gyroscope, accelerometer: raw readings (B, M, 3).
        t_truth: dense truth times (T,), s; in_gap (B, T) where the error is measured.
        truth_position: true positions (B, T, 3), m.
        T_body_imu: (B, 4, 4); timeshift: (B,), s (the simulation's, taken as calibrated).
        noise: the IMU's configured noise densities.
    """

    t_poses: torch.Tensor
    poses: torch.Tensor
    visible: torch.Tensor
    t_imu: torch.Tensor
    gyroscope: torch.Tensor
    accelerometer: torch.Tensor
    t_truth: torch.Tensor
    in_gap: torch.Tensor
    truth_position: torch.Tensor
    T_body_imu: torch.Tensor
    timeshift: torch.Tensor
    noise: object

    @property
    def batch(self) -> int:
        return self.poses.shape[0]


def simulate(seeds: list[int], distort=None, drift: bool = True) -> Sequences:
    """Sequences for ``seeds``; ``distort(gyroscope, accelerometer) -> (gyroscope, accelerometer)``, if
    given, is a sensor error applied to the readings (the learned-correction example's); ``drift``
    adds the drifting accelerometer bias."""
    records = []
    for seed in seeds:
        scenario = mocap_scenario(
            duration_s=DURATION_S, pose_rate_hz=10.0, position_noise_m=POSITION_SIGMA_M, rotation_noise_rad=ROTATION_SIGMA_RAD, seed=seed
        )
        gen = torch.Generator().manual_seed(1000 + seed)
        starts = torch.tensor([1.5, 5.5], dtype=F64) + 1.5 * torch.rand(2, generator=gen, dtype=F64)
        t_poses = scenario.t_poses_s
        visible = torch.ones_like(t_poses, dtype=torch.bool)
        t_truth = torch.arange(0.3, DURATION_S - 0.3, 0.01, dtype=F64)
        in_gap = torch.zeros_like(t_truth, dtype=torch.bool)
        for start in starts.tolist():
            visible &= (t_poses < start) | (t_poses > start + GAP_S)
            in_gap |= (t_truth > start) & (t_truth < start + GAP_S)
        imu = scenario.imu_data
        keep = (imu.t_s >= 0.2) & (imu.t_s < DURATION_S - 0.25)
        t_imu = imu.t_s[keep]
        # An accelerometer bias that drifts (the simulation's is constant): 0.05 m/s^2 over ~10 s.
        phase = 2 * torch.pi * torch.rand(3, generator=gen, dtype=F64)
        bias_drift = 0.05 * torch.sin(2 * torch.pi * t_imu.unsqueeze(-1) / 9.0 + phase) if drift else 0.0
        gyroscope, accelerometer = imu.gyroscope[keep], imu.accelerometer[keep] + bias_drift
        if distort is not None:
            gyroscope, accelerometer = distort(gyroscope, accelerometer)
        with torch.no_grad():
            truth = scenario.trajectory.evaluate(t_truth, derivatives=0).pose[:, :3, 3]
        records.append(
            dict(
                poses=scenario.T_world_body,
                visible=visible,
                t_imu=t_imu,
                gyroscope=gyroscope,
                accelerometer=accelerometer,
                in_gap=in_gap,
                truth=truth,
                T_body_imu=scenario.imu.T_body_imu().detach(),
                timeshift=scenario.imu.timeshift.detach(),
                t_poses=t_poses,
                t_truth=t_truth,
                noise=scenario.imu.noise,
            )
        )
    m = min(r["t_imu"].shape[0] for r in records)  # equal within a sample: the offsets drop 0-2 samples
    return Sequences(
        t_poses=records[0]["t_poses"],
        poses=torch.stack([r["poses"] for r in records]),
        visible=torch.stack([r["visible"] for r in records]),
        t_imu=torch.stack([r["t_imu"][:m] for r in records]),
        gyroscope=torch.stack([r["gyroscope"][:m] for r in records]),
        accelerometer=torch.stack([r["accelerometer"][:m] for r in records]),
        t_truth=records[0]["t_truth"],
        in_gap=torch.stack([r["in_gap"] for r in records]),
        truth_position=torch.stack([r["truth"] for r in records]),
        T_body_imu=torch.stack([r["T_body_imu"] for r in records]),
        timeshift=torch.stack([r["timeshift"].reshape(()) for r in records]),
        noise=records[0]["noise"],
    )


class Objective(nn.Module):
    def __init__(self, trajectory: SE3Spline, imu: ImuModel) -> None:
        super().__init__()
        self.trajectory = trajectory
        self.imu = imu


def initial_objective(data: Sequences, drifting_bias: bool = True) -> Objective:
    """Splines fitted to each sequence's visible poses (the gaps bridged by the fit's damping), zero
    biases, gravity straight down: nothing from the truth but the IMU's calibration.

    Args:
        drifting_bias: the accelerometer bias a 1 s spline with a random-walk prior (else constant).
    """
    num_knots = int(round(DURATION_S / KNOT_SPACING_S)) + 3
    references = []
    for b in range(data.batch):
        keep = data.visible[b]
        spline, _ = fit_pose_spline(data.t_poses[keep], data.poses[b, keep], KNOT_SPACING_S, t0=0.0, num_knots=num_knots)
        references.append(spline.reference_poses)
    trajectory = SE3Spline(torch.stack(references), KNOT_SPACING_S, 0.0)
    batch = data.batch
    bias_knots = int(DURATION_S) + 4  # time range [-0.5, 10.5] s covers the IMU clock
    imu = ImuModel(
        data.noise,
        gravity=Gravity(torch.tensor([0.0, 0.0, -STANDARD_GRAVITY], dtype=F64).repeat(batch, 1)),
        gyroscope_bias=ConstantBias(torch.zeros(batch, 3, dtype=F64)),
        accelerometer_bias=SplineBias(RdSpline(torch.zeros(batch, bias_knots, 3, dtype=F64), 1.0, -0.5))
        if drifting_bias
        else ConstantBias(torch.zeros(batch, 3, dtype=F64)),
        T_body_imu=data.T_body_imu,
        timeshift_spline_imu=data.timeshift,
    )
    return Objective(trajectory, imu)


def terms(data: Sequences, log_sigma_scale: torch.Tensor, gyroscope=None, accelerometer=None):
    """The solver's residual terms, the poses, the IMU readings and the bias random walk, as closed-form
    terms: the solver linearises them by their closed forms, the implicit gradient differentiates their
    residuals.

    Args:
        log_sigma_scale: ``(3,)`` log factors on the configured gyroscope and accelerometer noise and
            the accelerometer bias random walk (0: as configured); differentiable.
        gyroscope, accelerometer: readings to use instead of the raw ones, ``(B, M, 3)`` (differentiable).
    """
    gyroscope = data.gyroscope if gyroscope is None else gyroscope
    accelerometer = data.accelerometer if accelerometer is None else accelerometer
    scale = torch.exp(-log_sigma_scale)
    sigmas = {"position_sigma_m": POSITION_SIGMA_M, "rotation_sigma_rad": ROTATION_SIGMA_RAD}
    poses = pose_term(data.t_poses, data.poses, weight=data.visible, **sigmas)

    def imu_residuals(obj, trajectory):
        r_gyroscope, r_accelerometer = obj.imu.residuals(trajectory, data.t_imu, gyroscope, accelerometer)
        return torch.cat([r_gyroscope * scale[0], r_accelerometer * scale[1]], -1)

    def imu_linearisation(obj, trajectory):
        weight = scale[[0, 0, 0, 1, 1, 1]].detach().expand(*gyroscope.shape[:-1], 6)
        return obj.imu.linearised_residuals(trajectory, data.t_imu, gyroscope, accelerometer, weight)

    def bias_residuals(obj, trajectory):
        return obj.imu.accelerometer_bias.random_walk_residuals(data.noise.accelerometer_random_walk) * scale[2]

    def bias_linearisation(obj, trajectory):
        return obj.imu.accelerometer_bias.random_walk_linearisation(data.noise.accelerometer_random_walk).scaled(scale[2].detach())

    return [poses, ClosedFormTerm(imu_residuals, imu_linearisation), ClosedFormTerm(bias_residuals, bias_linearisation)]


def gap_positions(objective: Objective, parameters, data: Sequences) -> torch.Tensor:
    """Fitted positions at the truth times, ``(B, T, 3)``, differentiable in ``parameters``."""
    from torchspline.solvers import call_with_parameters

    return call_with_parameters(objective, parameters, lambda obj: obj.trajectory.evaluate(data.t_truth, derivatives=0).pose[..., :3, 3])


def gap_error_m(positions: torch.Tensor, data: Sequences) -> torch.Tensor:
    """Per sequence, the RMS position error in the gaps, ``(B,)`` metres."""
    squared = (positions - data.truth_position).square().sum(-1) * data.in_gap
    return (squared.sum(-1) / data.in_gap.sum(-1)).sqrt()
