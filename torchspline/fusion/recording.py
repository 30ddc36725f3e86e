"""A whole recording initialised window after window (:func:`initialise_recording`): closed-form windows
chained, with IMU-only fallbacks."""

from __future__ import annotations

import contextlib
import math
from typing import NamedTuple

import torch

from .._preintegration import (
    _preintegrate,
    _queries,
    _rotations,
    _rotations_at,
    _samples,
)
from ..errors import TorchsplineError
from ..lie import inverse_se3
from ..records import FeatureTracks, ImuMeasurements
from ..rig import CameraRig
from ..spline import SE3Spline
from .gravity import FusionInitialisationError, _window_samples, attitude_from_gravity
from .window import WindowInitialisation, _window_motion, _window_rays, closed_form_initialisation

__all__ = ["RecordingInitialisation", "initialise_recording"]


class RecordingInitialisation(NamedTuple):
    """What :func:`initialise_recording` returns.

    Attributes:
        trajectory: ``T_world_imu`` in IMU time over the windows, an :class:`~torchspline.SE3Spline`;
            the world is the first window's (z-up, origin at its first IMU position).
        gravity_world: ``(0, 0, -|g|)``, m/s², ``(3,)``.
        gyroscope_bias: rad/s, ``(3,)``, the median of the estimates of the windows ``"solved"``
            (zero where none passed the checks: a failed window's were 100x off).
        accelerometer_bias: m/s², ``(3,)``, likewise.
        windows: each window's :class:`WindowInitialisation`, in its own world.
        status: how each window was solved: ``"solved"`` (biases estimated), ``"biases held"`` (solved
            again with the biases held at the median of the solved windows, its own estimate having
            failed the checks of :func:`initialise_recording`), ``"velocity held"`` (no usable solve
            with the biases held, or one that disagrees with the chain where they overlap: solved again
            with the chain's velocity at its start held too), ``"propagated"`` (where that fails as
            well: the IMU integrated from the chain's attitude and velocity at the window's start, with
            the median biases, no landmarks) or ``"held still"`` (the rays agree with a rig at rest, or
            no usable solve in the first window: the gyroscope's rotation with the position held, zero
            velocity, no landmarks).
    """

    trajectory: SE3Spline
    gravity_world: torch.Tensor
    gyroscope_bias: torch.Tensor
    accelerometer_bias: torch.Tensor
    windows: list[WindowInitialisation]
    status: list[str]


def initialise_recording(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    *,
    window_s: float = 2.0,
    step_s: float = 1.5,
    start_s: float | None = None,
    end_s: float | None = None,
    knot_spacing_s: float = 0.1,
    gravity_magnitude: float = 9.80665,
    max_residual_rad: float = 0.01,
    bias_gate: float = 6.0,
    max_overlap_m: float = 0.05,
) -> RecordingInitialisation:
    """A truth-free starting trajectory of a whole recording from overlapping closed-form windows.

    Windows of ``window_s`` start every ``step_s`` (so consecutive ones overlap), and one more ends at
    ``end_s`` where the regular ones stop short of it; each is solved by
    :func:`closed_form_initialisation` in its own gravity-aligned world, then chained: window ``k + 1``
    is moved by the rigid motion that puts its first pose on the chain's pose at that time, and replaces
    the chain from there on. A cumulative spline is fitted to the chained IMU-rate poses
    (:func:`~torchspline.fit.fit_pose_spline`). Errors add up from window to window (each adds its
    position error at the joint, measured 1-6 cm per 2 s window with 0.5 px noise); the joint
    refinement is left to the solver.

    A window's solve is checked before it joins the chain, since one bad window moves everything after
    it: its RMS ray angle must be at most ``max_residual_rad``, and its biases within
    ``bias_gate`` robust deviations (1.4826 times the median absolute deviation, at least 2 mrad/s and
    0.05 m/s²) of the median over the solved windows, the biases being about constant over a recording
    (where at least 5 windows were solved).
    A window that fails (or whose solve raised :class:`FusionInitialisationError`) is taken as held
    still (the gyroscope's rotation less the median bias, the position held, zero velocity) where its
    rays agree: each track's rays, turned into the window's first IMU frame by that rotation, within
    ``max_residual_rad`` RMS of their mean direction. Otherwise it is solved again with the biases held
    at the median; that solve is kept where its positions agree with the chain's over the windows'
    overlap to ``max_overlap_m``. Otherwise (or where it fails) it is solved again with the chain's
    velocity at its start held as well (:func:`closed_form_initialisation`'s ``velocity_start``), kept on
    the same two checks, and where that fails too the window is propagated: the IMU, less the median
    biases, integrated from the chain's attitude and velocity at the window's start (a first window,
    with no chain to start from, is held still). That is what such windows are on real
    recordings: a rig at rest has no parallax, and the closed form's biases then wander (EuRoC's
    imu_april ends with 7 s at rest, where they reached 800 m/s²; with the biases held its solves
    there were 0.1-0.2 m off), a rig slowing down has too little of it for the scale (there, at 65 s,
    a held-bias solve put the chain 10 cm off the previous window within their 0.5 s of overlap, where
    the solved windows agree to 1-18 mm; with the chain's velocity held, 6 mm), or the view is lost for
    a moment; the joint refinement then moves the positions.

    Args:
        imu: unbatched IMU samples.
        tracks: unbatched feature tracks.
        rig: the camera rig (its calibration as given).
        window_s: window length, s (2 s: 1.5 s windows were marginal for the accelerometer bias).
        step_s: window start spacing, s, at most ``window_s``.
        start_s: the first window's start (default: 0.3 s after the first IMU sample).
        end_s: the last window ends at or before this (default: 0.05 s before the last IMU sample).
        knot_spacing_s: the spline's knot spacing, s.
        gravity_magnitude: m/s².
        max_residual_rad: the largest RMS ray angle of a usable window, rad (0.01 rad is 5 px at
            EuRoC's focal length; clean windows end at 0.5-1.5 mrad).
        bias_gate: how many robust deviations from the windows' median a usable window's biases may be.
        max_overlap_m: the largest distance, m, between a held-bias solve's positions and the chain's
            over their overlap (after the rigid motion that joins them) at which it is kept.

    Returns:
        A :class:`RecordingInitialisation`.

    Raises:
        TorchsplineError: ``step_s`` not in ``(0, window_s]`` or no window fits in the recording.
        FusionInitialisationError: no window of the recording can be solved.
    """
    from ..fit import fit_pose_spline

    if not 0 < step_s <= window_s:
        raise TorchsplineError(f"step_s must be in (0, window_s = {window_s}], got {step_s}")
    first = float(imu.t_s[0]) + 0.3 if start_s is None else float(start_s)
    last = float(imu.t_s[-1]) - 0.05 if end_s is None else float(end_s)
    count = math.floor((last - first - window_s) / step_s + 1e-9) + 1
    if count < 1:
        raise TorchsplineError(
            f"no {window_s:g} s window fits between {first:.3f} s and {last:.3f} s ({last - first:.3f} s; by default the IMU's "
            f"first 0.3 s and last 0.05 s are left out, so a recording needs at least {window_s + 0.35:.2f} s of IMU samples)"
        )
    starts = [first + k * step_s for k in range(count)]
    if last - (starts[-1] + window_s) > 0.1 * step_s:  # one more window, ending at the end, so the tail is covered
        starts.append(last - window_s)
    solves: list[WindowInitialisation | None] = []
    reasons: list[str] = []
    for window_start in starts:
        try:
            solves.append(
                closed_form_initialisation(
                    imu, tracks, rig, t_start_s=window_start, t_end_s=window_start + window_s, gravity_magnitude=gravity_magnitude
                )
            )
        except FusionInitialisationError as error:
            solves.append(None)
            reasons.append(f"{window_start:.3f} s: {error}")
    solved = [w for w in solves if w is not None]
    if not solved:
        t_tracks = tracks.t_cam_s
        raise FusionInitialisationError(
            f"none of the {len(starts)} windows of {window_s} s could be solved (IMU {float(imu.t_s[0]):.3f}-{float(imu.t_s[-1]):.3f} s, "
            f"tracks {float(t_tracks.min()):.3f}-{float(t_tracks.max()):.3f} s); the first window's reason: {reasons[0]}"
            if t_tracks.numel()
            else f"none of the {len(starts)} windows of {window_s} s could be solved: the recording has no track observations"
        )
    # The biases that fallback windows hold come from the windows that pass the residual check only: a
    # failed window's were 100x off (20 % wrong matches, 3 s: -7.6 m/s^2 against -0.05), and as the
    # smaller of two (torch.median's lower middle value) they were taken, the fusion 1.8 m off.
    # Without a passing window, zero biases.
    fitting = [w for w in solved if w.residual_rms_rad <= max_residual_rad]
    rows = [torch.cat([w.gyroscope_bias, w.accelerometer_bias]) for w in fitting]
    biases = torch.stack(rows) if rows else solved[0].accelerometer_bias.new_zeros(1, 6)  # (W, 6)
    median = biases.quantile(0.5, dim=0)  # the mean of the middle two for an even count
    spread = 1.4826 * (biases - median).abs().quantile(0.5, dim=0)
    floor = torch.tensor([2e-3] * 3 + [0.05] * 3, dtype=median.dtype, device=median.device)
    gate = bias_gate * torch.maximum(spread, floor)

    def usable(window: WindowInitialisation | None) -> bool:
        if window is None or not window.residual_rms_rad <= max_residual_rad:
            return False
        if len(fitting) < 5:  # too few windows for their median and spread to say much
            return True
        deviation = torch.cat([window.gyroscope_bias, window.accelerometer_bias]) - median
        return bool((deviation.abs() <= gate).all())

    windows, status = [], []
    chain: _Chain | None = None
    for window_start, window in zip(starts, solves):
        window_end = window_start + window_s
        state = "solved"
        if not usable(window):
            state, window = _fallback(imu, tracks, rig, window_start, window_end, median, gravity_magnitude, max_residual_rad)
            if chain is not None and (window is None or (state == "biases held" and chain.overlap_m(window) > max_overlap_m)):
                state, window = _continued(
                    imu, tracks, rig, chain, window_start, window_end, median, gravity_magnitude,
                    max_residual_rad=max_residual_rad, max_overlap_m=max_overlap_m,
                )  # fmt: skip
            elif window is None:
                state, window = "held still", _held_still(imu, window_start, window_end, median, gravity_magnitude)
        windows.append(window)
        status.append(state)
        chain = _Chain.start(window, gravity_magnitude) if chain is None else chain.joined(window)
    times, poses = chain.t_s, chain.T_world_imu
    trajectory, _ = fit_pose_spline(times, poses, knot_spacing_s, t0=float(times[0]))
    dtype = poses.dtype
    estimated = [torch.cat([w.gyroscope_bias, w.accelerometer_bias]) for w, state in zip(windows, status) if state == "solved"]
    final = torch.stack(estimated).quantile(0.5, dim=0) if estimated else median
    return RecordingInitialisation(
        trajectory=trajectory,
        gravity_world=torch.tensor([0.0, 0.0, -gravity_magnitude], dtype=dtype, device=poses.device),
        gyroscope_bias=final[:3],
        accelerometer_bias=final[3:],
        windows=windows,
        status=status,
    )


def _fallback(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    t_start_s: float,
    t_end_s: float,
    biases: torch.Tensor,
    gravity_magnitude: float,
    max_residual_rad: float,
) -> tuple[str, WindowInitialisation | None]:
    """A window whose own solve failed (:func:`initialise_recording`): held still where its rays agree
    with a rig at rest, else solved with ``biases`` ``(6,)`` held; ``(status, window)``, the window None
    where that solve fails too."""
    still = _still_rms_rad(imu, tracks, rig, t_start_s, t_end_s, biases) <= max_residual_rad
    if still and _specific_force_spread(imu, t_start_s, t_end_s, biases) <= _STILL_FORCE_SPREAD:
        return "held still", _held_still(imu, t_start_s, t_end_s, biases, gravity_magnitude)
    try:
        window = closed_form_initialisation(
            imu, tracks, rig, t_start_s=t_start_s, t_end_s=t_end_s, gravity_magnitude=gravity_magnitude,
            gyroscope_bias=biases[:3], accelerometer_bias=biases[3:], estimate_gyroscope_bias=False, estimate_accelerometer_bias=False,
        )  # fmt: skip
    except FusionInitialisationError:
        window = None
    if window is not None and window.residual_rms_rad <= max_residual_rad:
        return "biases held", window
    return "", None


def _continued(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    chain: _Chain,
    t_start_s: float,
    t_end_s: float,
    biases: torch.Tensor,
    gravity_magnitude: float,
    *,
    max_residual_rad: float,
    max_overlap_m: float,
) -> tuple[str, WindowInitialisation]:
    """A window that neither its own solve nor one with ``biases`` ``(6,)`` held can join the ``chain``
    with (:func:`initialise_recording`): solved with the chain's velocity at its start held too, kept
    within ``max_residual_rad`` RMS ray angle and ``max_overlap_m`` from the chain over the overlap,
    else the IMU integrated from the chain's state; ``(status, window)``."""
    rotation, velocity = chain.state_at(t_start_s)
    with contextlib.suppress(FusionInitialisationError):
        held = closed_form_initialisation(
            imu, tracks, rig, t_start_s=t_start_s, t_end_s=t_end_s, gravity_magnitude=gravity_magnitude,
            gyroscope_bias=biases[:3], accelerometer_bias=biases[3:], estimate_gyroscope_bias=False,
            estimate_accelerometer_bias=False, velocity_start=rotation.mT @ velocity,
        )  # fmt: skip
        if held.residual_rms_rad <= max_residual_rad and chain.overlap_m(held) <= max_overlap_m:
            return "velocity held", held
    return "propagated", _propagated(imu, t_start_s, t_end_s, biases, rotation, velocity, gravity_magnitude)


class _Chain(NamedTuple):
    """The windows chained so far (:func:`initialise_recording`): IMU times ``t_s`` ``(N,)``, poses
    ``T_world_imu`` ``(N, 4, 4)`` and velocities ``velocity_world`` ``(N, 3)`` in the first window's world,
    and gravity there as the last window has it, ``gravity_world`` ``(3,)``: every window's world is
    z-up, but the rigid motions that join them carry each window's attitude error at its start, so
    the chain's own z axis drifts from the vertical (a propagated window that took it for the vertical
    on imu_april's 43rd window gained 0.9 m/s in 2 s)."""

    t_s: torch.Tensor
    T_world_imu: torch.Tensor
    velocity_world: torch.Tensor
    gravity_world: torch.Tensor

    @staticmethod
    def start(window: WindowInitialisation, gravity_magnitude: float) -> _Chain:
        gravity = torch.tensor([0.0, 0.0, -gravity_magnitude], dtype=window.T_world_imu.dtype, device=window.t_s.device)
        return _Chain(window.t_s, window.T_world_imu, window.velocity_world, gravity)

    def _move(self, window: WindowInitialisation) -> torch.Tensor:
        """The rigid motion ``(4, 4)`` that puts the window's first pose on the chain's pose at that time."""
        join = int(torch.searchsorted(self.t_s, window.t_s[0]).clamp(max=len(self.t_s) - 1))
        return self.T_world_imu[join] @ inverse_se3(window.T_world_imu[0])

    def joined(self, window: WindowInitialisation) -> _Chain:
        """The chain with ``window``, moved onto it, replacing it from the window's first time on."""
        move = self._move(window)
        velocity = (move[:3, :3] @ window.velocity_world.unsqueeze(-1)).squeeze(-1)
        keep = self.t_s < window.t_s[0]
        return _Chain(
            torch.cat([self.t_s[keep], window.t_s]),
            torch.cat([self.T_world_imu[keep], move @ window.T_world_imu]),
            torch.cat([self.velocity_world[keep], velocity]),
            move[:3, 2] * -self.gravity_world.norm(),  # the window's gravity (0, 0, -|g|), moved
        )

    def overlap_m(self, window: WindowInitialisation) -> float:
        """The largest distance, m, between the window's positions (moved onto the chain) and the
        chain's at the same times, over their overlap; 0 where they do not overlap."""
        move = self._move(window)
        index = torch.searchsorted(self.t_s, window.t_s).clamp(max=len(self.t_s) - 1)
        shared = self.t_s[index] == window.t_s
        if not bool(shared.any()):
            return 0.0
        moved = (move @ window.T_world_imu[shared])[:, :3, 3]
        return float((moved - self.T_world_imu[index[shared], :3, 3]).norm(dim=-1).max())

    def state_at(self, t_s: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The attitude ``R_world_imu`` ``(3, 3)`` and velocity ``(3,)`` (m/s) of the chain's last sample
        at or before ``t_s``, in a z-up world (the chain's turned so that its gravity points down)."""
        at = torch.tensor(t_s, dtype=self.t_s.dtype, device=self.t_s.device)
        index = int((torch.searchsorted(self.t_s, at, right=True) - 1).clamp(min=0))
        level = attitude_from_gravity(self.gravity_world)
        return level @ self.T_world_imu[index, :3, :3], level @ self.velocity_world[index]


def _propagated(
    imu: ImuMeasurements,
    t_start_s: float,
    t_end_s: float,
    biases: torch.Tensor,
    rotation_world_start: torch.Tensor,
    velocity_world_start: torch.Tensor,
    gravity_magnitude: float,
) -> WindowInitialisation:
    """A window integrated from the IMU alone (:func:`initialise_recording`): the gyroscope and
    accelerometer less ``biases`` ``(6,)`` from the attitude ``rotation_world_start`` ``(3, 3)`` and the
    velocity ``velocity_world_start`` ``(3,)`` (m/s) at the window's start, in a z-up world with
    gravity ``(0, 0, -gravity_magnitude)`` and its origin at the first sample: ``R_k = R_0 R_0k``,
    ``v_k = v_0 + g t_k + R_0 Δv_k``, ``p_k = v_0 t_k + g t_k² / 2 + R_0 Δp_k`` with ``t_k`` from the
    first sample. No landmarks."""
    window = _window_samples(imu, t_start_s, t_end_s, 4)
    f64 = torch.float64
    t = window.t_s
    gyroscope, accelerometer = window.gyroscope.to(f64) - biases[:3], window.accelerometer.to(f64) - biases[3:]
    integrals = _preintegrate(_samples(t), gyroscope, accelerometer)
    start = rotation_world_start.to(f64)
    gravity_start = start.mT @ torch.tensor([0.0, 0.0, -gravity_magnitude], dtype=f64, device=t.device)
    T_world_imu, velocity = _window_motion(t, integrals, start.mT @ velocity_world_start.to(f64), gravity_start, start)
    return _without_landmarks(t, T_world_imu, velocity, gravity_start, biases)


def _without_landmarks(
    t: torch.Tensor, T_world_imu: torch.Tensor, velocity_world: torch.Tensor, gravity_start: torch.Tensor, biases: torch.Tensor
) -> WindowInitialisation:
    """A :class:`WindowInitialisation` of the IMU alone (:func:`_propagated`, :func:`_held_still`): no
    tracks, no residual, ``biases`` ``(6,)`` as given."""
    return WindowInitialisation(
        t_s=t,
        T_world_imu=T_world_imu,
        velocity_world=velocity_world,
        gravity_start=gravity_start,
        unconstrained_gravity_start=gravity_start,
        gyroscope_bias=biases[:3].clone(),
        accelerometer_bias=biases[3:].clone(),
        track_ids=torch.zeros(0, dtype=torch.int64, device=t.device),
        landmarks_world=torch.zeros(0, 3, dtype=T_world_imu.dtype, device=t.device),
        residual_rms_rad=math.nan,
        observations_used=0,
    )


# The largest spread of a window's specific force, turned into its first IMU frame, for the window to be
# held still (m/s^2, the largest standard deviation of the three axes; at rest it is gravity's, constant).
# Measured over 1.5 s windows: EuRoC imu_april at rest (66-72 s) 0.35-0.40 without the biases; simulated
# handheld motion 0.86-2.24, which two-frame tracks' rays (too little parallax in 50 ms) had passed as at
# rest, all three windows of a 5 s recording, ATE 182 mm.
_STILL_FORCE_SPREAD = 0.6


def _specific_force_spread(imu: ImuMeasurements, t_start_s: float, t_end_s: float, biases: torch.Tensor) -> float:
    """The largest standard deviation over the three axes of the window's specific force less
    ``biases[3:]``, turned into its first IMU frame by the gyroscope less ``biases[:3]`` (m/s^2); ``inf``
    with under 8 samples."""
    window = imu.between(t_start_s, t_end_s)
    if len(window.t_s) < 8:
        return math.inf
    f64 = torch.float64
    rotation = _rotations(_samples(window.t_s), window.gyroscope.to(f64) - biases[:3])
    force = (rotation @ (window.accelerometer.to(f64) - biases[3:]).unsqueeze(-1)).squeeze(-1)
    return float(force.std(0).max())


def _still_rms_rad(
    imu: ImuMeasurements, tracks: FeatureTracks, rig: CameraRig, t_start_s: float, t_end_s: float, biases: torch.Tensor
) -> float:
    """How far a window's rays are from a rig at rest: the RMS angle (rad) between each ray (references
    and the observations ``tracks.mask`` keeps, exposed in the window), turned into the window's first
    IMU frame by the gyroscope less ``biases[:3]``, and its track's mean direction, over tracks with at
    least two rays; ``inf`` where there are none. The camera's lever arm is left out (millimetres)."""
    window = imu.between(t_start_s, t_end_s)
    if len(window.t_s) < 8:
        return math.inf
    f64 = torch.float64
    t, gyroscope = window.t_s, window.gyroscope.to(f64) - biases[:3]
    count = tracks.reference_t_cam_s.shape[-1]
    pixels, track, t_ray, _ = _window_rays(tracks, rig, float(t[0]), float(t[-1]))
    rays = torch.bincount(track, minlength=count)
    kept = rays[track] >= 2
    if not bool(kept.any()):
        return math.inf
    rotation_ray = _rotations_at(_queries(t, t_ray[kept]), gyroscope, _rotations(_samples(t), gyroscope))
    imu_cam = inverse_se3(rig.T_cam_imu().detach().to(f64))
    direction = (rotation_ray @ imu_cam[:3, :3] @ rig.camera.unproject(pixels[kept]).detach().to(f64).unsqueeze(-1)).squeeze(-1)
    direction = torch.nn.functional.normalize(direction, dim=-1)
    mean = torch.zeros(count, 3, dtype=f64, device=t.device).index_add_(0, track[kept], direction)
    mean = torch.nn.functional.normalize(mean, dim=-1)[track[kept]]
    angle = torch.linalg.cross(direction, mean).norm(dim=-1).clamp(max=1.0).asin()
    return float(angle.square().mean().sqrt())


def _held_still(
    imu: ImuMeasurements, t_start_s: float, t_end_s: float, biases: torch.Tensor, gravity_magnitude: float
) -> WindowInitialisation:
    """A window taken as held still (:func:`initialise_recording`): the rotation of the gyroscope less
    ``biases[:3]``, the position at the origin and zero velocity; gravity from the mean specific force
    less ``biases[3:]`` in the start frame (the rig at rest), no landmarks."""
    window = _window_samples(imu, t_start_s, t_end_s, 2)
    f64 = torch.float64
    t = window.t_s
    accelerometer = window.accelerometer.to(f64) - biases[3:]
    rotation = _rotations(_samples(t), window.gyroscope.to(f64) - biases[:3])
    gravity = -(rotation @ accelerometer.unsqueeze(-1)).squeeze(-1).mean(0)
    gravity = gravity * (gravity_magnitude / gravity.norm().clamp(min=1e-9))
    world_start = attitude_from_gravity(gravity)
    T_world_imu = torch.eye(4, dtype=f64, device=t.device).repeat(len(t), 1, 1)
    T_world_imu[:, :3, :3] = world_start @ rotation
    return _without_landmarks(t, T_world_imu, torch.zeros(len(t), 3, dtype=f64, device=t.device), gravity, biases)
