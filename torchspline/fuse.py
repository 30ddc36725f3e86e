r"""Target-free visual-inertial fusion: trajectory, landmarks and biases from feature tracks and an IMU.

The full objective of Spline Fusion (eq. 9) without a calibration target: gyroscope and accelerometer
residuals at every IMU sample and the inverse-depth reprojection residuals of every tracked feature
(eq. 6, :class:`~torchspline.residuals.InverseDepthReprojectionResidual`), each observation and each
track's reference at their own row's exposure time (rolling shutter) or at the frame time (global).

:func:`fuse_tracks` runs

1. a gate against gross tracking errors (:func:`~torchspline.fusion.consistent_observations`:
   neighbouring observations of a track must agree under the gyroscope's rotation; a track whose two
   stretches agree within themselves and not with each other, :func:`~torchspline.fusion.track_jumps`,
   is split into two first), then the truth-free
   initialisation (:func:`~torchspline.fusion.initialise_recording`: IMU-only attitude
   and gravity direction, scale from the accelerometer, windows of a closed-form solve chained) and the
   landmarks' inverse depths triangulated on that trajectory;
2. the joint solve (:func:`~torchspline.solvers.landmarks.landmark_levenberg_marquardt`, inverse depths
   eliminated by a Schur complement) with a Huber kernel on the reprojection residuals, at the given
   pixel sigma;
3. the reprojection gate: the pixel sigma re-estimated from the residuals (median-based, so outliers do
   not inflate it), every observation (those the first gate rejected included) beyond ``gate_sigmas`` of
   it rejected, except in frames where that would reject most (not settled yet, they keep their flags),
   and the joint solve repeated at the estimated sigma.

Tracks whose reference lies before the trajectory's start (a camera that starts with its IMU) are
anchored at their first observation inside it.

Gauge: the world is the initialisation's, z up (gravity ``(0, 0, -|g|)`` held; the trajectory's attitude
carries the gravity direction), origin and yaw where the first window put them; they are not
observable, so compare trajectories after an SE(3) alignment (:func:`~torchspline.metrics.align_positions`,
``evo_ape --align``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from ._validation import check_positive
from .calibration import rig_imu_standard_deviations
from .errors import TorchsplineError
from .fusion import (
    RecordingInitialisation,
    consistent_observations,
    initialise_recording,
    split_tracks,
    track_jumps,
    triangulate_tracks,
)
from .fusion.window import _earliest_rays
from .imu import ConstantBias, Gravity, ImuModel, ImuNoise
from .records import FeatureTracks, ImuMeasurements, present_but_not_finite
from .residuals import Huber, ImuResidual, InverseDepthReprojectionResidual, SplineFusionObjective, imu_term
from .rig import CameraRig
from .solvers.covariance import GlobalCovariance, landmark_global_covariance
from .solvers.landmarks import LandmarkTerm, landmark_levenberg_marquardt
from .solvers.lm import SolverResult
from .spline import SE3Spline

__all__ = ["TrackFusion", "fuse_tracks", "frame_poses"]

# The chi-square median with 2 degrees of freedom, 2 ln 2: median(|r|^2) = 2 ln 2 sigma^2 for a 2D Gaussian.
_CHI2_2_MEDIAN = 2.0 * math.log(2.0)


# The formal standard deviations (norms over the axes) of a refined T_cam_imu above which it is said to
# be poorly determined. Simulated, refined from 7.7 mm and 0.35 deg off: 5 s recordings 21-52 mm and
# 0.10-0.29 deg (their errors 17-33 mm), 20 s 4.1-6.5 mm and 0.03-0.04 deg (5.4-8.4 mm); EuRoC
# imu_april's 20 s, see tests/test_euroc.py.
_REFINED_TRANSLATION_SIGMA_M = 5e-3
_REFINED_ROTATION_SIGMA_RAD = math.radians(0.2)


@dataclass
class TrackFusion:
    """What :func:`fuse_tracks` returns.

    Attributes:
        trajectory: ``T_world_imu`` in IMU time.
        rig: the camera rig, refined where asked (its parameters are the result's).
        imu: the IMU model: its constant biases are estimated, gravity ``(0, 0, -|g|)``.
        tracks: the observations used (inside the trajectory's time range), ``O`` of them, and every
            track's reference: the input's, or where that lies outside the range, the track's earliest
            observation inside it (no longer among the observations).
        observation_index: which of the input's observations they are, int64 ``(O,)``.
        inverse_depth: each track's inverse depth along its reference ray, 1/m, ``(L,)``.
        inlier: the observations the reprojection gate kept, bool ``(O,)`` (over ``tracks``).
        sigma_px: the pixel sigma the last solve used (estimated from the residuals).
        reprojection_rms_px: RMS of the inliers' reprojection errors, px.
        gyroscope_rms: RMS of the gyroscope residuals, rad/s.
        accelerometer_rms: RMS of the accelerometer residuals, m/s².
        imu_samples_used: IMU samples inside the trajectory's time range.
        initial: the initialisation.
        solves: the joint solves' results, in order (before and after the gate).
        data_range_s: ``(start, end)``, IMU time, s: the part of the trajectory the solves had data in
            (the trajectory less a margin at either end, more with ``refine_calibration``), where
            :func:`frame_poses` answers.
        inliers_without_projection: inliers whose landmark is not in front of the camera at them
            (their error is not finite, and they are not in ``reprojection_rms_px``).
        covariance: with ``refine_calibration``, the globals' formal covariance, the trajectory and
            the landmarks marginalised (:func:`~torchspline.solvers.landmark_global_covariance`, at the
            estimated ``sigma_px``); None without.
        standard_deviations: with ``refine_calibration``, the formal standard deviations from it, by the
            names of :attr:`~torchspline.calibration.CameraImuCalibration.standard_deviations`; None
            without.
        tracks_split: where the input's tracks were split, each stretch after a jump to another
            feature made a track of its own (:func:`~torchspline.fusion.track_jumps`): their number.
        track_origin: the input's track each of ``tracks``' landmarks comes from, int64 ``(L,)`` (the
            input's ``L0`` first, then one per split).
    """

    trajectory: SE3Spline
    rig: CameraRig
    imu: ImuModel
    tracks: FeatureTracks
    observation_index: torch.Tensor
    inverse_depth: torch.Tensor
    inlier: torch.Tensor
    sigma_px: float
    reprojection_rms_px: float
    gyroscope_rms: float
    accelerometer_rms: float
    imu_samples_used: int
    initial: RecordingInitialisation
    solves: list[SolverResult] = field(default_factory=list)
    data_range_s: tuple[float, float] | None = None
    inliers_without_projection: int = 0
    covariance: GlobalCovariance | None = None
    standard_deviations: dict[str, torch.Tensor] | None = None
    tracks_split: int = 0
    track_origin: torch.Tensor | None = None

    @property
    def warnings(self) -> list[str]:
        """Signs that the fusion may have failed, one line each (empty when there are none): a joint
        solve that did not converge, initialisation windows that were not solved on their own, a
        refined calibration that the data determine poorly (by its formal standard deviations),
        inliers far from their sigma (a simulated 10 s with 30 % wrong matches ended 22.8 m off at
        549,903 px RMS, its last solve converged), or over 1 % of the inliers without a projection
        (their landmarks behind the camera: 1359-4839 on recordings that start or end at rest, or
        refined from a poor start)."""
        found = [f"joint solve {i + 1} did not converge ({solve.reason})" for i, solve in enumerate(self.solves) if not solve.converged]
        if self.reprojection_rms_px > _RMS_OVER_SIGMA * self.sigma_px:
            found.append(
                f"the inliers' reprojection RMS is {self.reprojection_rms_px:.3g} px, {self.reprojection_rms_px / self.sigma_px:.0f}x the "
                f"pixel sigma {self.sigma_px:.3g} px: the trajectory does not fit the tracks"
            )
        inliers = int(self.inlier.sum())
        if self.inliers_without_projection > _UNPROJECTED_FRACTION * max(inliers, 1):
            found.append(
                f"{self.inliers_without_projection} of {inliers} inliers have their landmark behind the camera (no projection, "
                "left out of the RMS): the fusion has not converged there"
            )
        if self.covariance is not None and not bool(self.covariance.ok):
            found.append(
                "the refined calibration's covariance could not be computed (its standard deviations are written as null): "
                "the data may not determine it"
            )
        elif self.standard_deviations is not None:
            translation = float(self.standard_deviations["T_cam_imu_translation_m"].norm())
            rotation = float(self.standard_deviations["T_cam_imu_rotation_rad"].norm())
            if translation > _REFINED_TRANSLATION_SIGMA_M or rotation > _REFINED_ROTATION_SIGMA_RAD:
                found.append(
                    f"the refined T_cam_imu is poorly determined: formal standard deviations {translation * 1e3:.1f} mm and "
                    f"{math.degrees(rotation):.2f} deg, over {_REFINED_TRANSLATION_SIGMA_M * 1e3:g} mm or "
                    f"{math.degrees(_REFINED_ROTATION_SIGMA_RAD):g} deg; keep the camchain's unless a longer recording that "
                    "turns about every axis is fused"
                )
        initial = self.initial
        fallbacks = [f"{state} at {float(w.t_s[0]):.2f} s" for w, state in zip(initial.windows, initial.status) if state != "solved"]
        if fallbacks:
            found.append(f"{len(fallbacks)} of {len(initial.status)} initial windows not solved on their own: {', '.join(fallbacks)}")
        return found


# TrackFusion.warnings: the inliers' RMS over the pixel sigma, and the fraction of inliers without a
# projection, above which a fusion is said not to fit. Simulated clean 20 s: 1.4x and 0; EuRoC imu_april's
# corners as tracks 0.661 px (sigma estimated from the same residuals, so about 1.4x).
_RMS_OVER_SIGMA = 3.0
_UNPROJECTED_FRACTION = 0.01


def frame_poses(fusion: TrackFusion, t_cam_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The IMU's poses at the camera frames: ``(t_imu_s, T_world_imu)`` for the frames whose IMU time
    ``t_cam + timeshift`` lies where the solves had data (:attr:`TrackFusion.data_range_s`; the whole
    trajectory where that is None), ``(F',)`` and ``(F', 4, 4)``. The trajectory's ends beyond it hold
    what the initialisation left there: with ``refine_calibration`` (0.22 s at either end) a simulated
    10 s fusion's first frames lay 2.4-12.4 m off, and its ATE over every frame was 1110 mm against 8.4.

    Args:
        fusion: a result of :func:`fuse_tracks`.
        t_cam_s: frame times on the camera clock, float64 s, ``(F,)``.
    """
    with torch.no_grad():
        t_imu = t_cam_s + fusion.rig.timeshift.detach()
        start, end = fusion.trajectory.time_range if fusion.data_range_s is None else fusion.data_range_s
        t_imu = t_imu[(t_imu >= start) & (t_imu <= end)]
        return t_imu, fusion.trajectory.evaluate(t_imu, derivatives=0).pose


@torch.no_grad()
def _gated(errors: torch.Tensor, gate_px: float, t_cam_s: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """The observations within ``gate_px`` of their prediction, bool ``(O,)``, except in frames (``t_cam_s``
    ``(O,)``) where the gate would reject most: those keep their flags ``before``. Wrong matches are a
    few of a frame's observations; where most miss, the trajectory has not converged there yet (on
    EuRoC's imu_april the first solve left the last 5 s, at rest, 0.1-0.2 m off), and rejecting them
    would leave the IMU alone to hold it."""
    inlier = torch.isfinite(errors) & (errors <= gate_px)
    frames, frame = torch.unique(t_cam_s, return_inverse=True)
    observed = torch.zeros(len(frames), dtype=errors.dtype, device=errors.device).index_add_(0, frame, before.to(errors.dtype))
    kept = torch.zeros_like(observed).index_add_(0, frame, (inlier & before).to(errors.dtype))
    unsettled = (kept < 0.5 * observed)[frame]
    return torch.where(unsettled, before, inlier)


@torch.no_grad()
def _anchored_inside(
    tracks: FeatureTracks, consistent: torch.Tensor, reference_ok: torch.Tensor, rig: CameraRig, start: float, end: float
) -> tuple[FeatureTracks, torch.Tensor]:
    """The tracks with every reference inside the IMU time range ``(start, end)`` and kept by
    ``reference_ok`` (bool ``(L,)``), and which of their observations lie inside it too, bool ``(O,)``.

    A track whose reference is exposed outside the range (a real recording's camera starts with its
    IMU, and the trajectory begins a little later: every track seen in the first frames), or failed the
    gate, is anchored instead at its earliest observation inside it that ``consistent`` (bool ``(O,)``)
    keeps; that observation then serves as the reference and not as an observation. A track with none
    loses its observations."""
    t_obs = rig.exposure_time(tracks.t_cam_s, tracks.pixels[:, 1])
    t_ref = rig.exposure_time(tracks.reference_t_cam_s, tracks.reference_pixels[:, 1])
    observed = (t_obs > start) & (t_obs < end)
    anchored = (t_ref > start) & (t_ref < end) & reference_ok
    candidate = (observed & consistent & ~anchored[tracks.landmark]).nonzero().squeeze(-1)
    first = _earliest_rays(tracks.landmark[candidate], t_obs[candidate], t_ref.shape[0])  # into candidate, -1: none
    new_reference = torch.cat([candidate, candidate.new_zeros(1)])[first]  # -1 (none) reads the padding, unused
    moved = ~anchored & (first >= 0)
    if bool(moved.any()):
        landmarks, source = moved.nonzero().squeeze(-1), new_reference[moved]
        reference_t_cam_s, reference_pixels = tracks.reference_t_cam_s.clone(), tracks.reference_pixels.clone()
        reference_t_cam_s[landmarks], reference_pixels[landmarks] = tracks.t_cam_s[source], tracks.pixels[source]
        tracks = dataclasses.replace(tracks, reference_t_cam_s=reference_t_cam_s, reference_pixels=reference_pixels)
    is_reference = torch.zeros_like(observed)
    is_reference[new_reference[moved]] = True
    return tracks, observed & (anchored | moved)[tracks.landmark] & ~is_reference


def _reprojection_errors(residual: InverseDepthReprojectionResidual, trajectory: SE3Spline, tracks: FeatureTracks) -> torch.Tensor:
    """Each observation's reprojection error, px, ``(O,)``, whatever its mask; ``inf`` where the landmark
    is behind a camera."""
    with torch.no_grad():
        pixels, valid = residual.predict(trajectory, tracks)
        errors = (pixels - tracks.pixels).norm(dim=-1)
    return torch.where(valid, errors, torch.full_like(errors, math.inf))


# The central differences in the reference pixels (px).
_REFERENCE_STEP_PX = 1e-3


def _reference_jacobians(
    objective: SplineFusionObjective,
    trajectory: SE3Spline,
    tracks: FeatureTracks,
    term_for: Callable[[FeatureTracks], LandmarkTerm],
    residual: InverseDepthReprojectionResidual,
) -> torch.Tensor:
    """Each observation's whitened residual's derivative in its track's reference pixel, per pixel sigma
    (the reference's noise, which the inverse depth's ray takes as exact), ``(O, 2, 2)``: central
    differences, every reference moved at once (an observation reads its own track's only); the
    reference's row time moves with it."""
    rows = torch.arange(len(tracks.landmark), device=tracks.landmark.device)
    columns = []
    for axis in range(2):
        values = []
        for sign in (_REFERENCE_STEP_PX, -_REFERENCE_STEP_PX):
            moved = tracks.reference_pixels.clone()
            moved[:, axis] += sign
            term = term_for(dataclasses.replace(tracks, reference_pixels=moved))
            with torch.no_grad():
                values.append(term.residual(objective, trajectory, trajectory, rows, residual.inverse_depth[term.landmark]))
        columns.append((values[0] - values[1]) / (2 * _REFERENCE_STEP_PX))
    return torch.stack(columns, -1) * residual.sigma_px


def fuse_tracks(
    imu: ImuMeasurements,
    tracks: FeatureTracks,
    rig: CameraRig,
    noise: ImuNoise,
    *,
    rolling_shutter: bool = True,
    refine_calibration: bool = False,
    knot_spacing_s: float = 0.1,
    sigma_px: float = 1.0,
    huber_sigmas: float = 2.0,
    gate_sigmas: float = 4.0,
    gravity_magnitude: float = 9.80665,
    max_iterations: int = 20,
    tolerance: float = 1e-6,
    progress: Callable[[int, float], None] | None = None,
) -> TrackFusion:
    """Estimate the trajectory, the landmarks and the IMU biases from feature tracks and IMU samples.

    Args:
        imu: unbatched IMU samples (IMU clock, the same time base as ``tracks``); those its mask marks
            absent are left out.
        tracks: unbatched feature tracks (camera clock).
        rig: the camera, ``T_cam_imu``, ``timeshift_cam_imu`` and line delay to start from (copied, not
            changed); with ``rolling_shutter`` False its line delay is replaced by 0.
        noise: the IMU's noise densities.
        rolling_shutter: model the rows' exposure times with the rig's line delay; False for the global
            shutter model (every row at the frame time).
        refine_calibration: also estimate ``T_cam_imu``, the time shift and (rolling shutter) the line delay.
        knot_spacing_s: the trajectory's knot spacing, s.
        sigma_px: the pixel sigma of the first solve (re-estimated from the residuals for the second).
        huber_sigmas: the Huber kernel's threshold, in sigmas.
        gate_sigmas: observations whose reprojection error exceeds this many estimated sigmas are rejected.
        gravity_magnitude: local gravity, m/s².
        max_iterations: Levenberg-Marquardt iterations at most, per solve.
        tolerance: a solve stops when an accepted step lowers the cost by less than this, relatively
            (1e-6: the last iterations before it moved positions by micrometres on simulated recordings).
        progress: called with (iteration, cost) after every accepted step.

    Returns:
        A :class:`TrackFusion`.

    Raises:
        TorchsplineError: ``sigma_px``, ``knot_spacing_s`` or ``gravity_magnitude`` not a positive number,
            an observation marked present whose pixel is not finite, no observation or IMU sample inside
            the initialised trajectory's range.
        FusionInitialisationError: no window of the initialisation can be solved.
    """
    # A zero or NaN sigma made the first solve's cost non-finite, so that it was skipped with a warning;
    # a negative one gave the positive one's answer.
    sigma_px = check_positive(sigma_px, "sigma_px", " of pixels", TorchsplineError)
    knot_spacing_s = check_positive(knot_spacing_s, "knot_spacing_s", " of seconds", TorchsplineError)
    gravity_magnitude = check_positive(gravity_magnitude, "gravity_magnitude", " of m/s^2", TorchsplineError)
    # Two NaN pixels in 7000 had made the first solve's cost NaN (skipped), and the sigma came from the
    # unsolved initialisation.
    bad = present_but_not_finite(tracks.mask, tracks.pixels)
    if bad.numel():
        raise TorchsplineError(
            f"expected finite pixels wherever tracks.mask marks an observation present, got {bad.shape[0]} that are not "
            f"(the first: observation {int(bad[0, 0])}): mark them absent in the mask"
        )
    # A NaN reference had ended in a TimeRangeError at "t = nan s" from the triangulation.
    bad = present_but_not_finite(None, tracks.reference_pixels, tracks.reference_t_cam_s.unsqueeze(-1))
    if bad.numel():
        raise TorchsplineError(
            f"expected finite reference pixels and times, got {bad.shape[0]} tracks whose reference is not "
            f"(the first: track {int(bad[0, 0])})"
        )
    line_delay = float(rig.line_delay.detach()) if rolling_shutter else 0.0
    rig = CameraRig(
        rig.camera,
        rig.T_cam_imu().detach(),
        timeshift_cam_imu=float(rig.timeshift.detach()),
        line_delay=line_delay,
        estimate_extrinsic=refine_calibration,
        estimate_timeshift=refine_calibration,
        estimate_line_delay=refine_calibration and rolling_shutter,
    )
    imu = imu.present()
    # A track that jumps to another feature (a tracker that hands an ended track's id to a new one) is
    # split there, the stretch after the jump a track of its own: tied to the first stretch's reference,
    # 663 tracks recycled onto 174 ids had ended 336 mm off at 179 px (4.6 mm with their own ids).
    starts = track_jumps(imu, tracks, rig)
    if tracks.mask is not None:
        starts &= tracks.mask
    tracks, unsplit, track_origin = split_tracks(tracks, starts)
    own, reference_ok = consistent_observations(imu, tracks, rig, references=True)
    if tracks.mask is not None:
        own &= tracks.mask
    consistent = own & reference_ok[tracks.landmark]  # the initialisation's rays: a track on a bad reference goes
    screened = dataclasses.replace(tracks, mask=consistent)
    initial = initialise_recording(imu, screened, rig, knot_spacing_s=knot_spacing_s, gravity_magnitude=gravity_magnitude)
    trajectory = copy.deepcopy(initial.trajectory)  # the initialisation stays as it was, for comparison
    start, end = trajectory.time_range
    # Room for the time shift and line delay to move while refined: 2 knot spacings at either end.
    margin = 0.02 + (2 * knot_spacing_s if refine_calibration else 0.0)
    # A track whose reference failed the gate is anchored on its earliest consistent observation, as one
    # whose reference lies outside the trajectory (with the reference, its good observations went too:
    # 15 corrupted first observations took 194 good ones out of the fusion, or had them counted as rejected).
    tracks, inside = _anchored_inside(tracks, own, reference_ok, rig, start + margin, end - margin)
    selected = inside.nonzero().squeeze(-1)
    used = tracks.select(selected)
    inlier = own[selected]
    keep = (imu.t_s > start + margin) & (imu.t_s < end - margin)
    if not bool(inside.any()) or not bool(keep.any()):
        raise TorchsplineError(
            f"no feature observation or IMU sample inside the initialised trajectory's range [{start:.3f}, {end:.3f}] s "
            f"({int(inside.sum())} observations, {int(keep.sum())} IMU samples)"
        )
    imu_used = imu.select(keep)

    triangulation = triangulate_tracks(trajectory, rig, dataclasses.replace(used, mask=inlier))
    model = ImuModel(
        noise,
        gravity=Gravity(initial.gravity_world),
        gyroscope_bias=ConstantBias(initial.gyroscope_bias),
        accelerometer_bias=ConstantBias(initial.accelerometer_bias),
    )
    model.gravity.tangent.requires_grad_(False)  # gauge: the trajectory's attitude carries gravity's direction
    residual = InverseDepthReprojectionResidual(rig, triangulation.inverse_depth, sigma_px=sigma_px, kernel=Huber(huber_sigmas))
    objective = SplineFusionObjective(trajectory, imu=ImuResidual(model), tracks=residual)
    imu_terms = [imu_term(imu_used)]

    def landmark_term(inlier: torch.Tensor, tracks: FeatureTracks = used) -> LandmarkTerm:
        gated = dataclasses.replace(tracks, mask=inlier)

        def track_term(o, reference, t, rows, depth):
            return o.tracks(t, gated.select(rows), reference_trajectory=reference, inverse_depth=depth)

        def track_linearisation(o, reference, t, rows, depth):
            return o.tracks.linearised(reference, t, gated.select(rows), depth)

        return LandmarkTerm(track_term, gated.landmark, linearise=track_linearisation)

    def solve(inlier: torch.Tensor) -> SolverResult:
        return landmark_levenberg_marquardt(
            objective, trajectory, imu_terms, [landmark_term(inlier)], residual.inverse_depth,
            max_iterations=max_iterations, tolerance=tolerance, callback=progress,
        )  # fmt: skip

    solves = [solve(inlier)]
    errors = _reprojection_errors(residual, trajectory, used)
    finite = errors[torch.isfinite(errors) & inlier]
    estimated = float((finite.square().median() / _CHI2_2_MEDIAN).sqrt()) if finite.numel() else sigma_px
    inlier = _gated(errors, gate_sigmas * estimated, used.t_cam_s, inlier)
    residual.sigma_px = estimated
    solves.append(solve(inlier))
    errors = _reprojection_errors(residual, trajectory, used)
    covariance = sigmas = None
    if refine_calibration:
        terms = [landmark_term(inlier)]
        references = _reference_jacobians(objective, trajectory, used, lambda moved: landmark_term(inlier, moved), residual)
        covariance = landmark_global_covariance(
            objective, trajectory, imu_terms, terms, residual.inverse_depth, reference_jacobians=[references]
        )
        sigmas = rig_imu_standard_deviations(covariance, rig, model)

    with torch.no_grad():
        r_gyro, r_accel = model.residuals(trajectory, imu_used.t_s, imu_used.gyroscope, imu_used.accelerometer)
    kept = errors[inlier & torch.isfinite(errors)]
    return TrackFusion(
        trajectory=trajectory,
        rig=rig,
        imu=model,
        tracks=used,
        observation_index=unsplit[selected],
        tracks_split=int(starts.sum()),
        track_origin=track_origin,
        inverse_depth=residual.inverse_depth.detach().clone(),
        inlier=inlier,
        sigma_px=residual.sigma_px,
        reprojection_rms_px=float(kept.square().mean().sqrt()) if kept.numel() else math.nan,
        gyroscope_rms=float((r_gyro * noise.gyroscope_sigma).square().mean().sqrt()),
        accelerometer_rms=float((r_accel * noise.accelerometer_sigma).square().mean().sqrt()),
        imu_samples_used=int(keep.sum()),
        initial=initial,
        solves=solves,
        data_range_s=(start + margin, end - margin),
        inliers_without_projection=int((inlier & ~torch.isfinite(errors)).sum()),
        covariance=covariance,
        standard_deviations=sigmas,
    )
