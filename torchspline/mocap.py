r"""An IMU against a motion-capture trajectory: ``T_body_imu``, the clock offset, biases and gravity.

:func:`calibrate_imu_to_mocap` is the Python API behind ``torchspline mocap``. A motion-capture system
gives poses ``T_world_body`` of a rigid body (its markers' frame) on its own clock; an IMU on that body
reads on its clock, ``t_imu = t_poses + timeshift_poses_imu``. Per sequence the unknowns are

- a cumulative :class:`~torchspline.SE3Spline` of ``T_world_body`` in pose time,
- ``T_body_imu`` (the IMU's pose in the body frame), ``timeshift_poses_imu``,
- constant gyroscope and accelerometer biases, and the direction of gravity in the mocap world frame
  (its magnitude held, as Kalibr does),

found by least squares on the pose residuals (position / σ_p, rotation / σ_R at every pose sample) and
the whitened gyroscope and accelerometer residuals of every IMU sample inside the trajectory.

Initialisation, per sequence, from the data only: the spline fitted to the poses
(:func:`~torchspline.fit.fit_pose_spline`), then :func:`~torchspline.initialisation.initialise_imu_on_trajectory`
(clock offset by correlating angular-velocity magnitudes, ``R_body_imu`` by aligning angular
velocities, gravity and biases by linear least squares; the IMU's position in the body starts at 0).
A batched solve also initialises its sequences together: one masked pose fit for all of them and
their clock-offset searches in lockstep
(:func:`~torchspline.initialisation.initialise_imus_on_trajectories`).

Several sequences are solved together by batched Levenberg-Marquardt (:mod:`torchspline.solvers.lm`),
one batch per group of similar lengths: shorter sequences are padded (masked rows, control poses no
residual touches), and each sequence keeps its own damping and stops on its own, so ``batched=False``
(one solve after another) gives the same answers.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from ._term_linearisation import ClosedFormTerm, TermLinearisation
from ._validation import check_count, check_positive
from .calibration import data_margin_s, non_finite_warnings
from .errors import InitialisationError, TorchsplineError
from .fit import _knot_layout, fit_pose_spline
from .imu import STANDARD_GRAVITY, ConstantBias, Gravity, ImuModel, ImuNoise
from .initialisation import START_TOLERANCE, InitialImu, initialise_imus_on_trajectories
from .lie import pose_from_parts
from .records import ImuMeasurements, MocapSequence, present_but_not_finite, stack_padded
from .residuals import pose_residuals, pose_rows
from .solvers.covariance import GlobalCovariance, global_covariance, pose_standard_deviations
from .solvers.lm import SolverResult, levenberg_marquardt
from .spline import SE3Spline

__all__ = ["MocapCalibration", "calibrate_imu_to_mocap", "progress_total"]

# Residual rows per solver term: per sequence of a batch on a GPU, and on CPU for the whole batch (but
# at least _MIN_SEQUENCE_ROWS of each sequence). On the 2-core CPU, with the IMU term linearised in
# closed form (ImuModel.linearised_residuals), a batch of 8 10 s sequences fitted in 9.05 and 7.13 s
# with 1024 rows of each per term against 10.21 and 8.08 s with 512 (two alternating runs; 8.93 and
# 8.43 s with 2048). Under forward mode through the IMU term, 512 had been the fastest (its 27 tangent
# directions multiplied the working memory). On a GPU, where one launch serves more rows for about the
# same time, the larger chunks are kept (not measured).
_CHUNK_ROWS = 8192
_MIN_SEQUENCE_ROWS = 256

# A batch pads its sequences to the longest (masked rows, knots no residual reaches), and the padding
# costs as much work as data: a batched solve takes sequences of at least this fraction of the longest
# one's rows, and the others go to batches of their own. Measured, 3 simulated 10 s sequences and one
# of 40 s: in one batch 31.5 s, one after another 17.3 s.
_BATCH_LENGTH_RATIO = 0.8

# The solver's relative-cost tolerance in the rounds before the last: they only set the noise inflation
# (the residuals' RMS per block), which a cost converged to 1e-7 gives to far better than the
# variance-component estimate itself; the last round, at the default 1e-10, polishes the parameters.
# Measured on 4 simulated 10 s sequences (seeds 0-3): 15 -> 12 iterations batched, 14-15 -> 12-13 per
# sequence alone; T_body_imu moves by 1.4e-10, the time shift by 1e-10 s, the inflations not in 4 digits.
# On the whole EuRoC V1_01_easy flight 35 -> 33 iterations, T_body_imu moves by 2e-7, the time shift by 1e-7 s.
_ROUND_TOLERANCE = 1e-7
# And at most this many iterations in those rounds. Starting at the configured sigmas, a real flight's
# first round is a large-residual problem that Gauss-Newton converges on slowly (the whole V1_01_easy
# flight: 20 iterations, the cost falling by 1e-6 to 1e-7 each, to max_iterations), while the block RMS it
# is there for has settled after a few: capped at 5, the inflations are the same to 6 digits, T_body_imu
# moves by 1.8e-9 rad and 3.7e-9 m and the time shift by 1.3e-5 ms, and the fit takes 2.3 instead of
# 3.9 s (16 instead of 33 iterations). The simulated 10 s sequences' rounds stop before 5 anyway.
_ROUND_ITERATIONS = 5


@dataclass
class MocapCalibration:
    """The result of :func:`calibrate_imu_to_mocap` for one sequence.

    Attributes:
        T_body_imu: ``(4, 4)``, the IMU's pose in the mocap body frame.
        timeshift_poses_imu: seconds, ``t_imu = t_poses + timeshift``.
        gyroscope_bias: rad/s, ``(3,)``.
        accelerometer_bias: m/s², ``(3,)``.
        gravity_world: free-fall acceleration in the mocap world frame, m/s², ``(3,)``.
        gyroscope_rms: RMS gyroscope residual, rad/s.
        accelerometer_rms: RMS accelerometer residual, m/s².
        position_rms_m: RMS distance of the trajectory from the mocap positions, m.
        rotation_rms_rad: RMS angle between the trajectory and the mocap rotations, rad.
        imu_samples_used: IMU samples in the solve.
        poses_used: mocap poses in the solve.
        solver: this sequence's solver report (all rounds).
        initial: the initialisation.
        noise_inflation: the factors the configured sigmas were multiplied by in the last round
            (position, rotation, gyroscope, accelerometer; 1 where the residuals are at or below them).
        standard_deviations: formal standard deviations, the trajectory marginalised
            (:func:`~torchspline.solvers.global_covariance`, with the last round's sigmas):
            ``T_body_imu_rotation_rad`` ``(3,)`` (about the body frame's axes), ``T_body_imu_translation_m``
            ``(3,)``, ``timeshift_poses_imu_s`` ``()``, ``gyroscope_bias_rad_s`` ``(3,)``,
            ``accelerometer_bias_m_s2`` ``(3,)``. Optimistic for real data's correlated errors.
    """

    T_body_imu: torch.Tensor
    timeshift_poses_imu: float
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    gravity_world: torch.Tensor
    gyroscope_rms: float
    accelerometer_rms: float
    position_rms_m: float
    rotation_rms_rad: float
    imu_samples_used: int
    poses_used: int
    solver: SolverResult
    initial: InitialImu
    noise_inflation: dict[str, float]
    standard_deviations: dict[str, torch.Tensor] | None = None

    @property
    def warnings(self) -> list[str]:
        """Formal standard deviations that could not be computed
        (:func:`~torchspline.calibration.non_finite_warnings`), one line; empty when there are none."""
        return non_finite_warnings(self.standard_deviations)


def _merge(rounds: list[SolverResult]) -> SolverResult:
    """One report over the solver rounds of a sequence: costs concatenated, the last round's verdict."""
    return SolverResult(
        cost=[c for r in rounds for c in r.cost],
        converged=rounds[-1].converged,
        reason=rounds[-1].reason,
        iterations=sum(r.iterations for r in rounds),
        rejected=sum(r.rejected for r in rounds),
    )


def _similar_lengths(sequences: Sequence[MocapSequence]) -> list[list[int]]:
    """The sequences' indices in batches of similar length (:data:`_BATCH_LENGTH_RATIO`), each in input
    order, the longest batch first; length counts residual rows (IMU samples present and poses)."""
    samples = [int(s.imu.t_s.shape[-1]) if s.imu.mask is None else int(s.imu.mask.sum()) for s in sequences]
    rows = [m + int(s.t_poses_s.shape[-1]) for m, s in zip(samples, sequences)]
    groups: list[list[int]] = []
    for i in sorted(range(len(sequences)), key=lambda i: -rows[i]):
        if groups and rows[i] >= _BATCH_LENGTH_RATIO * rows[groups[-1][0]]:
            groups[-1].append(i)
        else:
            groups.append([i])
    return [sorted(group) for group in groups]


def progress_total(sequences: Sequence[MocapSequence], batched: bool = True, max_iterations: int = 20, noise_rounds: int = 2) -> int:
    """The most calls that :func:`calibrate_imu_to_mocap` with these arguments makes of its ``progress``
    callback (one per accepted iteration): the noise rounds' and the last round's iteration caps, once
    per batched solve (one per group of similar lengths) or once per sequence (``batched=False``)."""
    _check_rounds(max_iterations, noise_rounds)
    solves = len(_similar_lengths(sequences)) if batched else len(sequences)
    return solves * (noise_rounds * min(max_iterations, _ROUND_ITERATIONS) + max_iterations)


def _check_rounds(max_iterations: object, noise_rounds: object) -> None:
    """A TorchsplineError unless ``max_iterations`` is an int >= 1 and ``noise_rounds`` one >= 0."""
    check_count(max_iterations, "max_iterations", 1, TorchsplineError)
    check_count(noise_rounds, "noise_rounds", 0, TorchsplineError)


@dataclass
class _Prepared:
    spline: SE3Spline
    initial: InitialImu
    imu: ImuMeasurements  # the samples inside the trajectory (with margins)
    t_poses_s: torch.Tensor
    T_world_body: torch.Tensor


def _check_finite(index: int, sequence: MocapSequence) -> None:
    """A :class:`~torchspline.errors.TorchsplineError` naming the first non-finite pose or present
    IMU sample of sequence ``index`` (a NaN would otherwise surface as a failed factorisation)."""
    imu = sequence.imu
    samples = torch.cat([imu.t_s.unsqueeze(-1), imu.gyroscope, imu.accelerometer], -1)
    checks = (
        ("pose", sequence.T_world_body.flatten(-2), None, "finite poses"),
        ("IMU sample", samples, imu.mask, "finite samples, or the sample masked absent"),
    )
    for name, values, present, expected in checks:
        bad = present_but_not_finite(present, values)
        if bad.numel():
            row = int(bad[0, 0])
            raise TorchsplineError(f"sequence {index}: {name} {row} is not finite ({values[row].tolist()}); expected {expected}")


def _centred(T_world_body: torch.Tensor) -> torch.Tensor:
    """The poses ``(P, 4, 4)`` in the world frame moved to their mean position, which nothing the
    calibration returns depends on. A control pose's left increment turns it about the world's origin,
    so far from it (UTM coordinates of an RTK-GNSS ground truth) rotation and translation are coupled
    by the lever arm: with the world 30 km away a simulated 6 s fit ended unconverged at 0.029 deg and
    6.5 mm from the truth instead of 0.011 deg and 4.2 mm, at 100 km its gyroscope RMS 12x the noise."""
    centred = T_world_body.clone()
    centred[..., :3, 3] -= T_world_body[..., :3, 3].mean(-2, keepdim=True)
    return centred


def _prepare(
    sequences: Sequence[MocapSequence], knot_spacing_s: float, numbers: Sequence[int], batched: bool, max_offset_s: float = 0.5
) -> list[_Prepared]:
    """Per sequence (numbered ``numbers`` in messages), the spline fitted to its poses and the
    IMU's initialisation on it (clock offsets up to ``max_offset_s``); ``batched``: one batched pose
    fit and offset search for all of them."""
    for index, sequence in zip(numbers, sequences):
        t_poses = sequence.t_poses_s
        if not bool((t_poses[1:] > t_poses[:-1]).all()):
            raise InitialisationError(f"sequence {index}: pose timestamps must strictly increase")
        _check_finite(index, sequence)
    # Every sequence's spline starts at its first pose, so the batch shares t0 = 0 (and the knot times).
    t_rel = [sequence.t_poses_s - sequence.t_poses_s[0] for sequence in sequences]
    poses = [_centred(sequence.T_world_body.to(torch.float64)) for sequence in sequences]
    batched_spline = None
    if batched and len(sequences) > 1:
        t_padded, mask = stack_padded(t_rel)
        batched_spline, _ = fit_pose_spline(t_padded, stack_padded(poses)[0], knot_spacing_s, mask=mask, t0=0.0, tolerance=START_TOLERANCE)
        # Each sequence's own spline: the knots its poses reach (the batch's others are unreached).
        own = [_knot_layout(t, knot_spacing_s, 0.0, None, batched_spline.order)[1] for t in t_rel]
        splines = [SE3Spline(batched_spline.reference_poses[b, :k].clone(), knot_spacing_s, 0.0) for b, k in enumerate(own)]
    else:
        splines = [fit_pose_spline(t, pose, knot_spacing_s, t0=0.0, tolerance=START_TOLERANCE)[0] for t, pose in zip(t_rel, poses)]
    imus = [sequence.imu.present() for sequence in sequences]
    imu_t = [imu.t_s - sequence.t_poses_s[0] for imu, sequence in zip(imus, sequences)]
    initial = initialise_imus_on_trajectories(
        splines,
        imu_t,
        [imu.gyroscope for imu in imus],
        [imu.accelerometer for imu in imus],
        knot_spacing_s=knot_spacing_s,
        max_offset_s=max_offset_s,
        batched_trajectory=batched_spline,
        labels=[f"sequence {index}: " for index in numbers],
    )
    prepared = []
    margin = data_margin_s(knot_spacing_s)
    for index, imu, spline, start, t, t_imu, pose in zip(numbers, imus, splines, initial, t_rel, imu_t, poses):
        begin, end = spline.time_range
        spline_time = t_imu - start.timeshift_body_imu
        keep = (spline_time > begin + margin) & (spline_time < end - margin)
        if int(keep.sum()) < 10:
            raise InitialisationError(f"sequence {index}: expected IMU samples within the mocap poses' time span, got {int(keep.sum())}")
        gyroscope, accelerometer = imu.gyroscope[keep].to(torch.float64), imu.accelerometer[keep].to(torch.float64)
        prepared.append(_Prepared(spline, start, ImuMeasurements(t_imu[keep], gyroscope, accelerometer), t, pose))
    return prepared


class _MocapObjective(nn.Module):
    def __init__(self, trajectory: SE3Spline, imu: ImuModel) -> None:
        super().__init__()
        self.trajectory = trajectory
        self.imu = imu


def _solve(
    prepared: list[_Prepared],
    noise: ImuNoise,
    knot_spacing_s: float,
    position_sigma_m: float,
    rotation_sigma_rad: float,
    gravity_magnitude: float,
    max_iterations: int,
    noise_rounds: int,
    progress: Callable[[int, float], None] | None,
) -> list[MocapCalibration]:
    knots = max(p.spline.num_knots for p in prepared)
    references = [p.spline.reference_poses for p in prepared]
    references = torch.stack([torch.cat([r, r[-1:].expand(knots - r.shape[0], 4, 4)]) for r in references])
    trajectory = SE3Spline(references, knot_spacing_s, 0.0)
    # Each sequence's own end: a step that moves its samples onto the padding is rejected, as alone.
    trajectory.sequence_segments = torch.tensor([p.spline.num_segments for p in prepared], device=references.device)
    t_imu, imu_mask = stack_padded([p.imu.t_s for p in prepared])
    gyroscope, _ = stack_padded([p.imu.gyroscope for p in prepared])
    accelerometer, _ = stack_padded([p.imu.accelerometer for p in prepared])
    t_poses, pose_mask = stack_padded([p.t_poses_s for p in prepared])
    measured, _ = stack_padded([p.T_world_body for p in prepared])
    initial = [p.initial for p in prepared]
    gravity = torch.stack([torch.nn.functional.normalize(i.gravity_world.to(torch.float64), dim=-1) for i in initial])
    device = references.device
    zero = torch.zeros(3, dtype=torch.float64, device=device)
    model = ImuModel(
        noise,
        gravity=Gravity(gravity_magnitude * gravity),
        gyroscope_bias=ConstantBias(torch.stack([i.gyroscope_bias.to(torch.float64) for i in initial])),
        accelerometer_bias=ConstantBias(torch.stack([i.accelerometer_bias.to(torch.float64) for i in initial])),
        T_body_imu=torch.stack([pose_from_parts(i.R_body_imu.to(torch.float64), zero) for i in initial]),
        timeshift_spline_imu=torch.tensor([i.timeshift_body_imu for i in initial], dtype=torch.float64, device=device),
        estimate_extrinsic=True,
        estimate_timeshift=True,
    )
    objective = _MocapObjective(trajectory, model)
    imu_weight = imu_mask.unsqueeze(-1).to(torch.float64)
    pose_weight = pose_mask.unsqueeze(-1).to(torch.float64)
    # Per sequence, the factors the nominal sigmas of [position, rotation, gyroscope, accelerometer] are
    # inflated by (variance components, see calibrate_imu_to_mocap); 1 to start.
    inflation = torch.ones(len(prepared), 4, dtype=torch.float64, device=device)

    def pose_factor(rows: slice) -> torch.Tensor:
        """The pose rows' mask over their inflated sigmas, ``(B, rows, 6)``."""
        return pose_weight[:, rows] / inflation[:, None, [0, 0, 0, 1, 1, 1]]

    def imu_factor(rows: slice) -> torch.Tensor:
        """The IMU rows' mask over their inflated sigmas, ``(B, rows, 6)``."""
        return imu_weight[:, rows] / inflation[:, None, [2, 2, 2, 3, 3, 3]]

    pose_sigmas = (position_sigma_m, rotation_sigma_rad)

    def pose_term(obj: _MocapObjective, traj, rows: slice) -> torch.Tensor:
        pose = traj.evaluate(t_poses[:, rows], derivatives=0).pose
        return pose_rows(pose, measured[:, rows], pose_factor(rows), pose_sigmas, jacobians=False)[0]

    def pose_linearisation(obj: _MocapObjective, traj, rows: slice) -> TermLinearisation:
        pose = traj.evaluate(t_poses[:, rows], derivatives=0).pose
        residual, d_outputs = pose_rows(pose, measured[:, rows], pose_factor(rows), pose_sigmas, jacobians=True)
        return TermLinearisation(residual, d_outputs, (0, 1, 2, 3, 4, 5), [], [])

    def imu_term(obj: _MocapObjective, traj, rows: slice) -> torch.Tensor:
        residuals = obj.imu.residuals(traj, t_imu[:, rows], gyroscope[:, rows], accelerometer[:, rows])
        return torch.cat(residuals, -1) * imu_factor(rows)

    def imu_linearisation(obj: _MocapObjective, traj, rows: slice) -> TermLinearisation | None:
        return obj.imu.linearised_residuals(traj, t_imu[:, rows], gyroscope[:, rows], accelerometer[:, rows], imu_factor(rows))

    # Rows in chunks: the solver linearises one term at a time, so its working memory follows the chunk
    # rather than the recordings' lengths.
    chunk = _CHUNK_ROWS if device.type != "cpu" else max(_MIN_SEQUENCE_ROWS, _CHUNK_ROWS // len(prepared))
    pose_chunks = [slice(i, i + chunk) for i in range(0, t_poses.shape[1], chunk)]
    terms = [ClosedFormTerm(functools.partial(pose_term, rows=r), functools.partial(pose_linearisation, rows=r)) for r in pose_chunks]
    imu_chunks = [slice(i, i + chunk) for i in range(0, t_imu.shape[1], chunk)]
    terms += [ClosedFormTerm(functools.partial(imu_term, rows=r), functools.partial(imu_linearisation, rows=r)) for r in imu_chunks]

    def block_rms() -> torch.Tensor:
        """Per sequence, the RMS per component of the four blocks' residuals in units of their
        configured sigmas, ``(B, 4)``: position, rotation, gyroscope, accelerometer."""
        with torch.no_grad():
            pose = trajectory.evaluate(t_poses, derivatives=0).pose
            pose_r = pose_residuals(pose, measured, position_sigma_m, rotation_sigma_rad).square() * pose_weight
            imu_r = torch.cat(model.residuals(trajectory, t_imu, gyroscope, accelerometer), -1).square() * imu_weight
            pose_n, imu_n = 3 * pose_mask.sum(-1, keepdim=True), 3 * imu_mask.sum(-1, keepdim=True)
            blocks = [
                pose_r[..., :3].sum((-1, -2)),
                pose_r[..., 3:].sum((-1, -2)),
                imu_r[..., :3].sum((-1, -2)),
                imu_r[..., 3:].sum((-1, -2)),
            ]
            return (torch.stack(blocks, -1) / torch.cat([pose_n, pose_n, imu_n, imu_n], -1)).sqrt()

    results = []
    for round_ in range(1 + noise_rounds):
        if round_:
            # Never below the configured noise: a fit that absorbs part of the noise would otherwise
            # shrink the sigmas round after round.
            inflation = block_rms().clamp_min(1.0)
        last = round_ == noise_rounds
        tolerance = {} if last else {"tolerance": _ROUND_TOLERANCE}
        iterations = max_iterations if last else min(max_iterations, _ROUND_ITERATIONS)
        result = levenberg_marquardt(objective, trajectory, terms, max_iterations=iterations, callback=progress, **tolerance)
        results.append(result.sequences if result.sequences else [result])
    sequences = [_merge([round_[b] for round_ in results]) for b in range(len(prepared))]
    sigma = _standard_deviations(global_covariance(objective, trajectory, terms), model)

    # Physical RMS: per component for the IMU, of the 3-vector norm for the poses (hence sqrt(3)).
    sigmas = [position_sigma_m * math.sqrt(3), rotation_sigma_rad * math.sqrt(3), noise.gyroscope_sigma, noise.accelerometer_sigma]
    rms = block_rms() * torch.tensor(sigmas, dtype=torch.float64, device=device)
    with torch.no_grad():
        body_imu = model.T_body_imu()
        gravity_world = model.gravity()
    out = []
    for b, p in enumerate(prepared):
        position_rms, rotation_rms, gyroscope_rms, accelerometer_rms = rms[b].tolist()
        out.append(
            MocapCalibration(
                T_body_imu=body_imu[b].clone(),
                timeshift_poses_imu=float(model.timeshift[b].detach()),
                gyroscope_bias=model.gyroscope_bias.value[b].detach().clone(),
                accelerometer_bias=model.accelerometer_bias.value[b].detach().clone(),
                gravity_world=gravity_world[b].clone(),
                gyroscope_rms=gyroscope_rms,
                accelerometer_rms=accelerometer_rms,
                position_rms_m=position_rms,
                rotation_rms_rad=rotation_rms,
                imu_samples_used=int(imu_mask[b].sum()),
                poses_used=int(pose_mask[b].sum()),
                solver=sequences[b],
                initial=p.initial,
                noise_inflation=dict(zip(("position", "rotation", "gyroscope", "accelerometer"), inflation[b].tolist())),
                standard_deviations={name: value[b].clone() for name, value in sigma.items()},
            )
        )
    return out


def _standard_deviations(covariance: GlobalCovariance, model: ImuModel) -> dict[str, torch.Tensor]:
    """:attr:`MocapCalibration.standard_deviations` of every sequence, ``(B, ...)`` each."""
    extrinsic = covariance.block(model.body_imu_tangent)
    rotation, translation = pose_standard_deviations(extrinsic, model.body_imu_tangent.detach(), model.T_body_imu().detach())
    return {
        "T_body_imu_rotation_rad": rotation,
        "T_body_imu_translation_m": translation,
        "timeshift_poses_imu_s": covariance.standard_deviation(model.timeshift),
        "gyroscope_bias_rad_s": covariance.standard_deviation(model.gyroscope_bias.value),
        "accelerometer_bias_m_s2": covariance.standard_deviation(model.accelerometer_bias.value),
    }


def calibrate_imu_to_mocap(
    sequences: Sequence[MocapSequence],
    noise: ImuNoise,
    *,
    knot_spacing_s: float = 0.05,
    batched: bool = True,
    position_sigma_m: float = 1e-4,
    rotation_sigma_rad: float = 1e-3,
    gravity_magnitude: float = STANDARD_GRAVITY,
    max_iterations: int = 20,
    noise_rounds: int = 2,
    progress: Callable[[int, float], None] | None = None,
    sequence_numbers: Sequence[int] | None = None,
    max_offset_s: float = 0.5,
) -> list[MocapCalibration]:
    """Calibrate IMUs against motion-capture trajectories, one result per sequence in input order.

    Args:
        sequences: the recordings (each on its own time base); IMU samples whose mask marks them absent
            are left out.
        noise: the IMUs' noise densities (whitening), shared by all sequences.
        knot_spacing_s: knot spacing of the body trajectories, seconds.
        batched: solve the sequences in batched solves (True), one per group of similar lengths
            (each at least 0.8 of its group's longest in rows, since a batch pads to its longest), or
            one after another (False); the answers agree.
        position_sigma_m: mocap position noise, m: a floor, raised by the noise rounds to the residuals'
            level where they exceed it (so it is better set too low than too high).
        rotation_sigma_rad: mocap rotation noise, rad, likewise. On the first 30 s of EuRoC V1_01_easy,
            1 mm / 0.5° (looser than that ground truth, whose residuals are 0.05 mm / 0.03°) let the IMU
            bend the trajectory and moved the time shift to 5.0 ms; 0.1 mm / 1 mrad gave 0.83 ms.
        gravity_magnitude: local gravity, m/s² (the direction is estimated).
        max_iterations: Levenberg-Marquardt iterations at most in the last round (and in the noise
            rounds, which take 5 at most).
        noise_rounds: solves after the first in which each block's sigmas (position, rotation,
            gyroscope, accelerometer) are raised to the RMS of its residuals where those exceed them (a
            variance-component estimate, never below the configured values). Real flights need it: on
            EuRoC V1_01_easy the accelerometer residuals are ~30x the datasheet noise (vibration the
            spline cannot follow), and at the datasheet weights the accelerometer alone would set
            ``T_body_imu``. 0 keeps the configured sigmas. The rounds before the last stop at a
            relative cost decrease of 1e-7 or after 5 iterations, the last at the solver's default
            1e-10 or ``max_iterations``.
        progress: called with (iteration, total cost) after each iteration that accepted a step.
        sequence_numbers: the numbers that error messages give the sequences, one each (default 0, 1,
            ...; a shard of a longer list passes its own indices).
        max_offset_s: the largest clock offset between the IMU and the poses searched, seconds (an
            InitialisationError where the data say it lies beyond).

    Returns:
        A list of :class:`MocapCalibration`.

    Raises:
        ValueError: no sequences, an entry that is not a :class:`~torchspline.MocapSequence`, ``noise`` not
            an :class:`~torchspline.ImuNoise`, a non-positive knot spacing or sigma, ``sequence_numbers`` of
            another length, or a non-finite pose or present IMU sample (naming the sequence and the row).
        InitialisationError: a sequence too short, without IMU samples inside its poses' time span, or
            with motion that does not excite the rotation axes (naming the sequence).
    """
    if not sequences:
        raise ValueError("expected at least one mocap sequence, got none")
    # Before any work: a dict read from imu.yaml had failed with an AttributeError after the initialisation.
    if not isinstance(noise, ImuNoise):
        raise TorchsplineError(f"noise must be an ImuNoise (ImuNoise.from_kalibr for an imu.yaml mapping), got {type(noise).__name__}")
    for index, sequence in enumerate(sequences):
        if not isinstance(sequence, MocapSequence):
            raise TorchsplineError(f"sequences must be MocapSequence records, got {type(sequence).__name__} at position {index}")
    numbers = list(range(len(sequences))) if sequence_numbers is None else [int(n) for n in sequence_numbers]
    if len(numbers) != len(sequences):
        raise TorchsplineError(f"expected one sequence number per sequence ({len(sequences)}), got {len(numbers)}")
    knot_spacing_s = check_positive(knot_spacing_s, "knot_spacing_s", " of seconds", TorchsplineError)
    position_sigma_m = check_positive(position_sigma_m, "position_sigma_m", " of metres", TorchsplineError)
    rotation_sigma_rad = check_positive(rotation_sigma_rad, "rotation_sigma_rad", " of radians", TorchsplineError)
    gravity_magnitude = check_positive(gravity_magnitude, "gravity_magnitude", " of m/s^2", TorchsplineError)
    _check_rounds(max_iterations, noise_rounds)
    settings = (noise, knot_spacing_s, position_sigma_m, rotation_sigma_rad, gravity_magnitude, max_iterations, noise_rounds, progress)
    if batched:  # every batch initialised before any is solved, so that bad input fails first
        batches = [
            (group, _prepare([sequences[i] for i in group], knot_spacing_s, [numbers[i] for i in group], True, max_offset_s))
            for group in _similar_lengths(sequences)
        ]
        results = {i: result for group, prepared in batches for i, result in zip(group, _solve(prepared, *settings))}
        return [results[i] for i in range(len(sequences))]
    prepared = [p for n, sequence in zip(numbers, sequences) for p in _prepare([sequence], knot_spacing_s, [n], False, max_offset_s)]
    return [result for p in prepared for result in _solve([p], *settings)]
