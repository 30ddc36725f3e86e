"""Target-free fusion (fuse.py, the outlier gates of torchspline.fusion, `torchspline fuse`): accuracy against the truth."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
import yaml
from helpers import masked_garbage

from torchspline import io
from torchspline.cli import main
from torchspline.errors import ShapeError, TorchsplineError
from torchspline.fuse import frame_poses, fuse_tracks
from torchspline.fusion import closed_form_initialisation, consistent_observations, split_tracks, track_jumps
from torchspline.metrics import align_positions, associate
from torchspline.records import FeatureTracks
from torchspline.sim_tracks import tracks_scenario

F64 = torch.float64


@pytest.fixture(scope="module")
def outliers():
    return tracks_scenario(duration_s=5.0, seed=0, outlier_fraction=0.05, landmarks=250)


def screened(tracks: FeatureTracks, mask: torch.Tensor) -> FeatureTracks:
    return dataclasses.replace(tracks, mask=mask)


def test_consistent_observations_catch_wrong_matches(outliers):
    keep = consistent_observations(outliers.imu_data, outliers.observations, outliers.rig)
    wrong = outliers.outlier
    # Measured here: 98.0 % caught, 0.06 % of the rest lost (20 s, seeds 0 and 1: 98.3 / 98.9 %, 0.23 / 0.30 %).
    assert float((~keep & wrong).sum() / wrong.sum()) > 0.95
    assert float((~keep & ~wrong).sum() / (~wrong).sum()) < 0.01


def test_split_tracks_makes_each_start_the_reference_of_a_new_track():
    # Track 0: reference at 0.0, observations at 0.1 .. 0.5, starts at 0.2 and 0.4; track 1 untouched.
    t = torch.tensor([0.3, 0.1, 0.2, 0.5, 0.4, 0.15], dtype=F64)
    landmark = torch.tensor([0, 0, 0, 0, 0, 1])
    pixels = torch.arange(12, dtype=F64).reshape(6, 2)
    references = torch.tensor([0.0, 0.05], dtype=F64)
    tracks = FeatureTracks(t, pixels, landmark, references, torch.zeros(2, 2, dtype=F64), torch.ones(6, dtype=torch.bool))
    starts = torch.tensor([False, False, True, False, True, False])
    split, kept, origin = split_tracks(tracks, starts)
    assert kept.tolist() == [0, 1, 3, 5] and origin.tolist() == [0, 1, 0, 0]
    assert split.landmark.tolist() == [2, 0, 3, 1]  # 0.3 after the start at 0.2 (track 2), 0.5 after 0.4 (track 3)
    assert split.reference_t_cam_s.tolist() == [0.0, 0.05, 0.2, 0.4]
    assert torch.equal(split.reference_pixels[2:], pixels[[2, 4]]) and torch.equal(split.pixels, pixels[kept])
    assert split.mask.tolist() == [True] * 4
    same, all_kept, origin = split_tracks(tracks, torch.zeros(6, dtype=torch.bool))
    assert same is tracks and all_kept.tolist() == list(range(6)) and origin.tolist() == [0, 1]


@pytest.mark.parametrize("gates, jumps", [(2.0, False), (5.0, True)])
def test_a_track_jumps_beyond_three_gates_not_one(gates, jumps):
    # Exact tracks, the gate held at min_gate_px = 15 px: one long track's later observations shifted by
    # `gates` gates from its third on. Two gates apart is no jump (three are needed), five is one, at that
    # observation alone.
    scenario = tracks_scenario(duration_s=2.0, seed=2, landmarks=100, pixel_noise_px=0.0)
    obs = scenario.observations
    track = int(torch.bincount(obs.landmark).argmax())
    mine = (obs.landmark == track).nonzero().flatten()
    mine = mine[torch.argsort(obs.t_cam_s[mine])]
    assert len(mine) >= 6
    pixels = obs.pixels.clone()
    pixels[mine[2:]] += torch.tensor([gates * 15.0, 0.0], dtype=F64) * (1 if float(pixels[mine[2], 0]) < 376 else -1)
    shifted = dataclasses.replace(obs, pixels=pixels)
    found = track_jumps(scenario.imu_data, shifted, scenario.rig, gate_factor=1e-9, min_gate_px=15.0)
    assert found.nonzero().flatten().tolist() == ([int(mine[2])] if jumps else [])


@pytest.mark.slow
def test_tracks_whose_ids_are_reused_are_split_where_they_jump():
    # A slot-based tracker hands an ended track's id to the next new one: 663 tracks on 174 ids had
    # ended 336 mm off at 179 px, nothing rejected (4.6 mm with their own ids). Now each reuse is found
    # and split off: measured 4.0 mm, 483 of 9264 observations rejected (the stretches of the reuses not
    # found, on their old tracks' references). (The review's scenario; the recording's own ids give no jump.)
    scenario = tracks_scenario(duration_s=4.0, seed=1)
    obs = scenario.observations
    count = obs.reference_t_cam_s.shape[0]
    # Every ray (references first), each track in the slot of the earliest track that ended before it began.
    t_ray = torch.cat([obs.reference_t_cam_s, obs.t_cam_s])
    track = torch.cat([torch.arange(count), obs.landmark])
    first = torch.full((count,), math.inf, dtype=F64).scatter_reduce(0, track, t_ray, "amin")
    last = torch.full((count,), -math.inf, dtype=F64).scatter_reduce(0, track, t_ray, "amax")
    slot_of, slot_end = torch.empty(count, dtype=torch.int64), []
    for i in torch.argsort(first).tolist():
        free = [s for s, end in enumerate(slot_end) if end < float(first[i])]
        slot_of[i] = free[0] if free else len(slot_end)
        if not free:
            slot_end.append(0.0)
        slot_end[int(slot_of[i])] = float(last[i])
    slots = len(slot_end)
    slot = slot_of[track]
    earliest = torch.full((slots,), math.inf, dtype=F64).scatter_reduce(0, slot, t_ray, "amin")
    is_reference = t_ray == earliest[slot]
    reference_ray = torch.full((slots,), -1, dtype=torch.int64)
    reference_ray = reference_ray.scatter_reduce(0, slot[is_reference], is_reference.nonzero().squeeze(-1), "amax")
    pixels = torch.cat([obs.reference_pixels, obs.pixels])
    rest = torch.ones(len(t_ray), dtype=torch.bool)
    rest[reference_ray] = False
    recycled = FeatureTracks(t_ray[rest], pixels[rest], slot[rest], t_ray[reference_ray], pixels[reference_ray])
    assert count > 3 * slots
    jumps = track_jumps(scenario.imu_data, recycled, scenario.rig)
    # Measured: 415 of the 489 reuses (the others land within 3 gates, or a stretch is too short to tell).
    assert 0.8 * (count - slots) <= int(jumps.sum()) <= count - slots
    assert int(track_jumps(scenario.imu_data, obs, scenario.rig).sum()) == 0
    fusion = fuse_tracks(scenario.imu_data, recycled, scenario.rig, scenario.imu.noise, rolling_shutter=True)
    rejected = int((~fusion.inlier).sum())
    print(f"split {fusion.tracks_split}, ATE {ate_mm(scenario, fusion):.2f} mm, {rejected} of {fusion.inlier.numel()} rejected")
    assert fusion.tracks_split == int(jumps.sum()) and ate_mm(scenario, fusion) < 8.0
    assert rejected < 0.07 * fusion.inlier.numel()


def test_closed_form_initialisation_removes_the_wrong_matches_the_gate_missed():
    scenario = tracks_scenario(duration_s=6.0, seed=0, outlier_fraction=0.05)
    keep = consistent_observations(scenario.imu_data, scenario.observations, scenario.rig)
    tracks = screened(scenario.observations, keep)
    clean = screened(scenario.observations, ~scenario.outlier)
    arguments = {"t_start_s": 0.3, "t_end_s": 2.3}
    reference = closed_form_initialisation(scenario.imu_data, clean, scenario.rig, **arguments)
    robust = closed_form_initialisation(scenario.imu_data, tracks, scenario.rig, **arguments)
    naive = closed_form_initialisation(scenario.imu_data, tracks, scenario.rig, outlier_rounds=0, **arguments)
    # Measured: 1.455 mrad with the outlier rounds, 1.458 with the true inliers; 149 mrad without the
    # rounds (a 540 px wrong match at a track's end, next to another, pulls the linear solve away).
    assert robust.residual_rms_rad < 1.1 * reference.residual_rms_rad
    assert naive.residual_rms_rad > 10 * reference.residual_rms_rad


def test_associate_pairs_the_nearest_within_the_limit():
    a = torch.tensor([0, 50, 100, 160, 400], dtype=torch.int64)
    b = torch.tensor([2, 45, 55, 150, 170], dtype=torch.int64)
    index_a, index_b = associate(a, b, max_difference_ns=10)
    assert index_a.tolist() == [0, 1, 3] and index_b.tolist() == [0, 1, 3]  # 50: 45 and 55 tie, the earlier wins
    assert [t.numel() for t in associate(a, b[:0])] == [0, 0]
    with pytest.raises(ShapeError, match="t_b_ns must strictly increase"):
        associate(a, b.flip(0))  # it paired 1 of 3
    with pytest.raises(ShapeError, match="int64 nanoseconds"):
        associate(torch.tensor([0.0, 5.0], dtype=torch.float64), torch.tensor([100.0], dtype=torch.float64))  # seconds


def test_align_positions_refuses_non_finite_positions():
    truth = torch.randn(10, 3, dtype=torch.float64)
    estimate = truth.clone()
    estimate[4, 1] = float("nan")
    with pytest.raises(ShapeError, match="estimate must hold finite positions, got a non-finite one in row 4"):
        align_positions(estimate, truth)  # a LinAlgError from the SVD before


def test_associate_takes_the_nearer_stamp_not_the_earlier():
    # 10 ns lies 10 after 0 and 2 before 12: the pair is (10, 12); the farther stamp, also within the limit, is not.
    index_a, index_b = associate(torch.tensor([10, 40], dtype=torch.int64), torch.tensor([0, 12, 41], dtype=torch.int64), 10)
    assert index_a.tolist() == [0, 1] and index_b.tolist() == [1, 2]


def test_align_positions_undoes_a_rigid_motion_and_reports_the_rms():
    from torchspline.lie import exp_so3

    gen = torch.Generator().manual_seed(5)
    truth = torch.randn(30, 3, generator=gen, dtype=F64) * torch.tensor([3.0, 2.0, 1.0], dtype=F64)
    turn = exp_so3(torch.tensor([0.3, -1.2, 2.0], dtype=F64))
    shift = torch.tensor([4.0, -2.0, 0.5], dtype=F64)
    exact = align_positions(truth @ turn.T + shift, truth)  # estimate = Q truth + c, so R = Q^T, t = -Q^T c
    assert torch.allclose(exact.rotation, turn.T, atol=1e-12) and torch.allclose(exact.translation, -turn.T @ shift, atol=1e-12)
    assert exact.rms_m < 1e-12
    noisy = truth @ turn.T + shift + 0.1 * torch.randn(30, 3, generator=gen, dtype=F64)
    found = align_positions(noisy, truth)
    errors = (noisy @ found.rotation.T + found.translation - truth).norm(dim=-1)  # evo's APE translation part
    assert torch.allclose(found.errors_m, errors, atol=1e-12)
    assert found.rms_m == pytest.approx(float(errors.square().mean().sqrt()), rel=1e-12)  # the RMS, not the mean
    assert found.rms_m > 1.01 * float(errors.mean())


def test_align_positions_returns_the_best_rotation_for_mirrored_positions():
    # A mirror image is best fitted by a reflection; the alignment must be a rotation (det +1), the best one:
    # no small turn of it lowers the error (Umeyama's determinant correction).
    from torchspline.lie import exp_so3

    gen = torch.Generator().manual_seed(6)
    truth = torch.randn(40, 3, generator=gen, dtype=F64) * torch.tensor([3.0, 2.0, 1.0], dtype=F64)
    mirrored = truth * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    found = align_positions(mirrored, truth)
    assert float(torch.det(found.rotation)) == pytest.approx(1.0, abs=1e-12)
    for axis in torch.eye(3, dtype=F64):
        for sign in (1.0, -1.0):
            turned = found.rotation @ exp_so3(sign * 1e-3 * axis)
            t = truth.mean(0) - turned @ mirrored.mean(0)
            rms = float((mirrored @ turned.T + t - truth).norm(dim=-1).square().mean().sqrt())
            assert rms >= found.rms_m - 1e-12


def ate_mm(scenario, fusion) -> float:
    t, poses = frame_poses(fusion, scenario.t_cam_s)
    with torch.no_grad():
        truth = scenario.trajectory.evaluate(t, derivatives=0).pose
    return align_positions(poses[:, :3, 3], truth[:, :3, 3]).rms_m * 1e3


@pytest.mark.slow
def test_fuse_tracks_rolling_against_global_shutter_model_with_wrong_matches():
    """Rolling-shutter data, 5 % wrong matches: the gates, and what the global-shutter model costs."""
    outliers = tracks_scenario(duration_s=3.0, seed=0, outlier_fraction=0.05, landmarks=250)
    ate, rejected_good = {}, {}
    for rolling in (True, False):
        fusion = fuse_tracks(outliers.imu_data, outliers.observations, outliers.rig, outliers.imu.noise, rolling_shutter=rolling)
        assert (float(fusion.rig.line_delay) == 0.0) != rolling
        wrong = outliers.outlier[fusion.observation_index]
        assert bool((~fusion.inlier[wrong]).all())  # measured: every wrong match rejected, with either model
        rejected_good[rolling] = float((~fusion.inlier & ~wrong).sum() / (~wrong).sum())
        ate[rolling] = ate_mm(outliers, fusion)
        assert all(solve.converged for solve in fusion.solves)
        assert fusion.warnings == [], fusion.warnings
    # Measured on these 3 s: ATE 2.84 mm with the rolling-shutter model, 15.1 mm with the global one;
    # good observations rejected 0.18 % and 0.75 % (5 s: 9.33 and 50.0 mm; 20 s: docs/benchmarks.md).
    assert ate[True] < 15.0
    assert ate[False] > 3 * ate[True]
    assert rejected_good[True] < 0.01 and rejected_good[False] < 0.02


def test_a_track_whose_reference_is_a_tracking_error_keeps_its_good_observations():
    # A rejected reference rejected its whole track: 15 corrupted first observations took their tracks'
    # good observations out of the fusion (before the trajectory) or had them counted as rejected (286
    # of 3051 against 15 errors). Now such a track is anchored on its earliest consistent observation.
    scenario = tracks_scenario(duration_s=3.0, seed=0, landmarks=250)
    tracks = scenario.observations
    seen = torch.bincount(tracks.landmark, minlength=tracks.reference_t_cam_s.shape[0])
    late = ((tracks.reference_t_cam_s > 0.6) & (seen >= 8)).nonzero().squeeze(-1)[:15]
    corrupted = tracks.reference_pixels.clone()
    corrupted[late] += torch.tensor([40.0, -30.0], dtype=F64)
    bad = dataclasses.replace(tracks, reference_pixels=corrupted)
    fusion = fuse_tracks(scenario.imu_data, bad, scenario.rig, scenario.imu.noise)
    theirs = torch.isin(tracks.landmark[fusion.observation_index], late)
    assert int(theirs.sum()) >= int(seen[late].sum()) - 2 * len(late)  # all but the new references
    assert float(fusion.inlier[theirs].float().mean()) > 0.95
    assert int((~fusion.inlier).sum()) < 30


def test_fuse_tracks_leaves_out_imu_samples_masked_absent():
    # Nonsense in every 7th IMU sample, masked absent: the fusion of the samples without them (its gate,
    # initialisation and solves all see the same samples).
    s = tracks_scenario(duration_s=3.0, seed=1, landmarks=150)
    masked, removed = masked_garbage(s.imu_data)
    got, expected = (fuse_tracks(imu, s.observations, s.rig, s.imu.noise, max_iterations=3) for imu in (masked, removed))
    assert torch.equal(got.inlier, expected.inlier)
    # Equal inputs, equal answers up to rounding (kernels may round differently by the data's alignment).
    assert torch.allclose(got.inverse_depth, expected.inverse_depth, rtol=1e-10, atol=0.0)
    assert torch.allclose(got.trajectory.reference_poses, expected.trajectory.reference_poses, rtol=0.0, atol=1e-10)
    assert ate_mm(s, got) < 20.0
    # What a failed fusion says (the CLI prints it): an unconverged solve, a window not solved on its own.
    from torchspline.solvers import SolverResult

    stopped = SolverResult(converged=False, reason="reached max_iterations = 3")
    initial = got.initial._replace(status=["solved", "propagated", *got.initial.status[2:]])
    failed = dataclasses.replace(got, solves=[got.solves[0], stopped], initial=initial)
    assert failed.warnings[0] == "joint solve 2 did not converge (reached max_iterations = 3)"
    assert failed.warnings[1].startswith(f"1 of {len(initial.status)} initial windows not solved on their own: propagated at ")


@pytest.mark.slow
def test_fuse_tracks_refines_a_wrong_calibration():
    from torchspline.lie import exp_so3, log_so3
    from torchspline.rig import CameraRig

    scenario = tracks_scenario(duration_s=5.0, seed=0, landmarks=250)
    T_cam_imu = scenario.rig.T_cam_imu().detach().clone()
    T_cam_imu[:3, :3] = exp_so3(torch.tensor([0.005, -0.003, 0.002], dtype=F64)) @ T_cam_imu[:3, :3]  # 0.35 degrees
    T_cam_imu[:3, 3] += torch.tensor([0.005, -0.005, 0.003], dtype=F64)  # 7.7 mm
    true_shift = float(scenario.rig.timeshift.detach())
    line_delay = float(scenario.rig.line_delay.detach())
    rig = CameraRig(scenario.rig.camera, T_cam_imu, timeshift_cam_imu=true_shift + 0.003, line_delay=line_delay)
    fusion = fuse_tracks(scenario.imu_data, scenario.observations, rig, scenario.imu.noise, refine_calibration=True)
    error = torch.linalg.inv(scenario.rig.T_cam_imu().detach()) @ fusion.rig.T_cam_imu().detach()
    # Measured on these 5 s: rotation 0.35 -> 0.078 degrees, time shift 3 -> -0.93 ms, line delay 30.2
    # us/row (true 30), ATE 22.4 mm (39.4 mm with the calibration held); the translation got worse,
    # 7.7 -> 23.8 mm: 5 s of handheld motion hardly constrain it.
    assert float(log_so3(error[:3, :3]).norm()) * 180 / math.pi < 0.15
    assert abs(float(fusion.rig.timeshift.detach()) - true_shift) < 1.5e-3
    assert abs(float(fusion.rig.line_delay.detach()) - 3e-5) < 1e-6
    assert ate_mm(scenario, fusion) < 30.0
    # The data hardly determine the translation, and the formal standard deviations say so (20.7 mm and
    # 0.095 deg measured; a translation 2-21 cm off a true start on 3-5 s had come without a word).
    sigma = fusion.standard_deviations
    assert 0.01 < float(sigma["T_cam_imu_translation_m"].norm()) < 0.05
    assert any(w.startswith("the refined T_cam_imu is poorly determined: formal standard deviations") for w in fusion.warnings), (
        fusion.warnings
    )


@pytest.mark.slow
def test_the_refined_calibrations_formal_standard_deviations_match_its_errors(monkeypatch):
    # Four simulated 5 s recordings refined from 7.7 mm, 0.35 deg and 3 ms off: the errors of T_cam_imu
    # (6 axes), the time shift and the line delay over their formal standard deviations. Measured: RMS
    # 0.85 over the 32; 2.8 with the references' noise left out (the inverse depths' rays take each
    # track's reference pixel as exact, and its noise is shared by the track's observations).
    from torchspline import fuse as fuse_module
    from torchspline.lie import exp_so3, log_so3
    from torchspline.rig import CameraRig

    def ratios() -> torch.Tensor:
        found = []
        for seed in range(4):
            scenario = tracks_scenario(duration_s=5.0, seed=seed, landmarks=250)
            true = scenario.rig
            T_cam_imu = true.T_cam_imu().detach().clone()
            T_cam_imu[:3, :3] = exp_so3(torch.tensor([0.005, -0.003, 0.002], dtype=F64)) @ T_cam_imu[:3, :3]
            T_cam_imu[:3, 3] += torch.tensor([0.005, -0.005, 0.003], dtype=F64)
            shift, line_delay = float(true.timeshift.detach()), float(true.line_delay.detach())
            rig = CameraRig(true.camera, T_cam_imu, timeshift_cam_imu=shift + 0.003, line_delay=line_delay)
            fusion = fuse_tracks(scenario.imu_data, scenario.observations, rig, scenario.imu.noise, refine_calibration=True)
            got, want = fusion.rig.T_cam_imu().detach(), true.T_cam_imu().detach()
            sigma = fusion.standard_deviations
            found += [
                log_so3(got[:3, :3] @ want[:3, :3].mT) / sigma["T_cam_imu_rotation_rad"],  # about the camera's axes
                (got[:3, 3] - want[:3, 3]) / sigma["T_cam_imu_translation_m"],
                ((fusion.rig.timeshift.detach() - shift) / sigma["timeshift_cam_imu_s"]).reshape(1),
                ((fusion.rig.line_delay.detach() - line_delay) / sigma["line_delay_s_per_row"]).reshape(1),
            ]
        return torch.cat(found)

    with_references = ratios()
    assert 0.5 < float(with_references.square().mean().sqrt()) < 1.5, with_references
    # The same with the references taken as exact (zero derivatives in them): H^-1 alone.
    monkeypatch.setattr(fuse_module, "_reference_jacobians", lambda o, t, tracks, *rest: torch.zeros(len(tracks.landmark), 2, 2, dtype=F64))
    assert float(ratios().square().mean().sqrt()) > 1.8


@pytest.mark.slow
def test_frames_where_the_solves_had_no_data_are_left_out():
    # Refined from 10 deg, 100 mm and 50 ms off, the solves leave 0.22 s at either end without data, and
    # the trajectory there holds what the initialisation left: the first frames 2.4-12.4 m off, and
    # the ATE over every frame 1110 mm; over the frames the solves had data in, 9.3 mm. (The review's
    # scenario.)
    from torchspline.lie import exp_se3
    from torchspline.rig import CameraRig

    scenario = tracks_scenario(duration_s=10.0, seed=0)
    xi = torch.tensor([0.1 / math.sqrt(3)] * 3 + [math.radians(10) / math.sqrt(3)] * 3, dtype=F64)
    true = scenario.rig
    rig = CameraRig(
        true.camera, exp_se3(xi) @ true.T_cam_imu().detach(), timeshift_cam_imu=0.057, line_delay=float(true.line_delay.detach())
    )
    fusion = fuse_tracks(scenario.imu_data, scenario.observations, rig, scenario.imu.noise, refine_calibration=True)
    start, end = fusion.data_range_s
    assert start == pytest.approx(fusion.trajectory.time_range[0] + 0.22) and end == pytest.approx(fusion.trajectory.time_range[1] - 0.22)
    t_imu, _ = frame_poses(fusion, scenario.t_cam_s)
    assert bool(((t_imu >= start) & (t_imu <= end)).all()) and len(t_imu) > 0.9 * len(scenario.t_cam_s)
    assert ate_mm(scenario, fusion) < 15.0


@pytest.mark.slow
def test_a_rejected_observation_near_the_end_leaves_the_solves_running(tmp_path):
    # One observation of a frame 0.2 s before the end moved to row -1200 (a tracking error): rejected,
    # it was moved to row 0 for the solve (finite_where_masked), exposed past the trajectory's end, and
    # the TimeRangeError skipped both joint solves ("the initial cost is not finite", 0 iterations; 84
    # observations rejected where 5 are now). (The review's case.)
    import yaml

    folder = tmp_path / "rec"
    assert main(["simulate", "--tracks", "--rolling-shutter", "--duration", "2.5", "--output", str(folder)]) == 0
    lines = (folder / "tracks.csv").read_text().splitlines()
    target = [i for i, line in enumerate(lines) if line.startswith("1600000002300000000,155,")]
    assert len(target) == 1
    t, track, u, _ = lines[target[0]].split(",")
    lines[target[0]] = f"{t},{track},{u},-1200.0"
    (folder / "tracks.csv").write_text("\n".join(lines) + "\n")
    output = tmp_path / "trajectory.txt"
    assert main(fuse_args(folder, output, "--rolling-shutter")) == 0
    solves = yaml.safe_load((tmp_path / "trajectory-calibration.yaml").read_text())["solver"]
    assert all(solve["iterations"] > 0 and solve["converged"] for solve in solves), solves


@pytest.mark.slow
def test_a_fusion_that_does_not_fit_its_tracks_is_warned_of():
    # 30 % wrong matches on 10 s (seed 1): the inliers' RMS had come to 46 px against a sigma of 0.67,
    # 9793 of 12599 inliers with their landmark behind the camera (through the command line 22.8 m
    # off); with the inverse depths' steps kept >= 0 (solvers.landmarks), 7.0 mm, though its initial
    # windows failed and its RMS is 6.7 px at a sigma of 2.0 (seeds 0 and 2: 2.4 m, 8.2 mm): a knife's
    # edge, which fusion.track_jumps' gate moves either way (fusion/outliers.py). Warned of.
    scenario = tracks_scenario(duration_s=10.0, seed=1, outlier_fraction=0.3)
    fusion = fuse_tracks(scenario.imu_data, scenario.observations, scenario.rig, scenario.imu.noise, rolling_shutter=True)
    assert ate_mm(scenario, fusion) < 20.0 and fusion.warnings
    # What a fusion that does not fit says: the inliers' RMS far from their sigma, landmarks behind the camera.
    failed = dataclasses.replace(fusion, reprojection_rms_px=46.0, inliers_without_projection=9793)
    assert any("does not fit the tracks" in w for w in failed.warnings), failed.warnings
    assert any("landmark behind the camera" in w for w in failed.warnings), failed.warnings
    # Half of the matches wrong: the first gate's median is a wrong match's distance, so it rejects
    # nothing, and the fusion fails (measured 729 mm): both joint solves say they did not converge.
    half = tracks_scenario(duration_s=10.0, seed=1, outlier_fraction=0.5)
    fusion = fuse_tracks(half.imu_data, half.observations, half.rig, half.imu.noise, rolling_shutter=True)
    assert ate_mm(half, fusion) > 100.0
    assert sum("did not converge" in w for w in fusion.warnings) == 2, fusion.warnings


def test_fuse_tracks_refuses_a_non_finite_pixel_marked_present():
    import dataclasses

    scenario = tracks_scenario(duration_s=1.0, landmarks=40, seed=2)
    pixels = scenario.observations.pixels.clone()
    pixels[7] = math.nan
    broken = dataclasses.replace(scenario.observations, pixels=pixels)
    with pytest.raises(TorchsplineError, match="observation 7"):
        fuse_tracks(scenario.imu_data, broken, scenario.rig, scenario.imu.noise)
    # A reference's had ended in a TimeRangeError at "t = nan s" from the triangulation.
    references = scenario.observations.reference_pixels.clone()
    references[3] = math.nan
    broken = dataclasses.replace(scenario.observations, reference_pixels=references)
    with pytest.raises(TorchsplineError, match=r"finite reference pixels and times, got 1 tracks .* track 3\)"):
        fuse_tracks(scenario.imu_data, broken, scenario.rig, scenario.imu.noise)


@pytest.mark.slow
def test_a_moving_rig_is_not_held_still_for_short_tracks():
    # Tracks of at most 4 frames (2 of 3 windows solved): the first window's rays showed too little
    # parallax to tell motion from rest, and it was held still while the rig moved (ATE 44.9 mm, 2002 of
    # 6149 inliers behind the camera). Held still now needs the specific force, turned into the window's
    # first frame, to stay put too (0.6 m/s^2; 1.8 here): 16.4 mm. With 2-frame tracks no window is
    # held still either (all 3 were), though that fusion stays poor (and warned of).
    scenario = tracks_scenario(duration_s=5.0, max_track_frames=4)
    fusion = fuse_tracks(scenario.imu_data, scenario.observations, scenario.rig, scenario.imu.noise, rolling_shutter=True)
    assert "held still" not in fusion.initial.status and ate_mm(scenario, fusion) < 25.0
    pairs = tracks_scenario(duration_s=5.0, max_track_frames=2)
    fusion = fuse_tracks(pairs.imu_data, pairs.observations, pairs.rig, pairs.imu.noise, rolling_shutter=True)
    assert "held still" not in fusion.initial.status and fusion.warnings


def test_finite_where_masked_keeps_finite_masked_values():
    pixels = torch.tensor([[1.0, 2.0], [float("nan"), 5.0], [3.0, 4.0]], dtype=F64)
    mask = torch.tensor([True, False, False])
    tracks = FeatureTracks(
        torch.zeros(3, dtype=F64), pixels, torch.zeros(3, dtype=torch.int64), torch.zeros(1, dtype=F64), torch.zeros(1, 2, dtype=F64), mask
    )
    assert torch.equal(tracks.finite_where_masked().pixels, torch.tensor([[1.0, 2.0], [0.0, 5.0], [3.0, 4.0]], dtype=F64))


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("tracks")
    args = ["--duration", "3", "--outlier-fraction", "0.05", "--landmarks", "250"]
    assert main(["simulate", "--tracks", "--rolling-shutter", *args, "--output", str(folder)]) == 0
    return folder


def fuse_args(folder: Path, output: Path, *extra: str) -> list[str]:
    return [
        "fuse",
        "--imu", str(folder / "imu0.csv"),
        "--tracks", str(folder / "tracks.csv"),
        "--camera", str(folder / "camchain.yaml"),
        "--imu-config", str(folder / "imu.yaml"),
        "--output", str(output),
        *extra,
    ]  # fmt: skip


@pytest.mark.slow
def test_fuse_command_end_to_end(recording, tmp_path, capsys):
    output = tmp_path / "trajectory.txt"
    plot = tmp_path / "plot.png"
    args = fuse_args(recording, output, "--rolling-shutter", "--truth", str(recording / "truth_trajectory.txt"), "--plot", str(plot))
    assert main(args) == 0
    err = capsys.readouterr().err
    estimate, truth = io.read_poses(output), io.read_poses(recording / "truth_trajectory.txt")
    assert estimate.format == "tum"
    mine, theirs = associate(estimate.t_ns, truth.t_ns, max_difference_ns=1000)
    assert len(mine) == len(estimate.t_ns) > 0.8 * len(truth.t_ns)  # every frame in the trajectory's range
    ate = align_positions(estimate.T_world_body[mine, :3, 3], truth.T_world_body[theirs, :3, 3]).rms_m * 1e3
    # Measured on this 3 s recording: ATE 2.84 mm over 54 of its 59 frames (6 s: 2.05 mm; 20 s: docs/benchmarks.md).
    assert ate < 6.0
    assert f"ATE after SE(3) alignment: {ate:.2f} mm" in err
    assert plot.stat().st_size > 10_000
    result = yaml.safe_load((tmp_path / "trajectory-calibration.yaml").read_text())
    expected = yaml.safe_load((recording / "truth.yaml").read_text())
    assert result["cam0"]["line_delay"] == expected["cam0"]["line_delay"]  # held as given
    # Measured: biases off by 0.73 mrad/s and 0.016 m/s^2 at most (3 s of data).
    assert max(abs(a - b) for a, b in zip(result["imu0"]["gyroscope_bias"], expected["imu0"]["gyroscope_bias"])) < 1.5e-3
    assert max(abs(a - b) for a, b in zip(result["imu0"]["accelerometer_bias"], expected["imu0"]["accelerometer_bias"])) < 0.03
    residuals = result["residuals"]
    assert 0.5 < residuals["pixel_sigma_px"] < 0.8 and residuals["reprojection_rms_px"] < 1.1
    assert residuals["observations_rejected"] > 0 and residuals["tracks_split"] == 0 and "split" not in err
    assert "standard_deviations" not in result  # the calibration was held


@pytest.mark.slow
def test_fuse_command_writes_the_refined_calibrations_standard_deviations(recording, tmp_path, capsys):
    output = tmp_path / "trajectory.txt"
    assert main(fuse_args(recording, output, "--rolling-shutter", "--refine-calibration")) == 0
    err = capsys.readouterr().err
    sigma = yaml.safe_load((tmp_path / "trajectory-calibration.yaml").read_text())["standard_deviations"]
    assert set(sigma) == {
        "T_cam_imu_rotation_rad", "T_cam_imu_translation_m", "timeshift_cam_imu_s", "line_delay_s_per_row",
        "gyroscope_bias_rad_s", "accelerometer_bias_m_s2",
    }  # fmt: skip
    assert all(0 < value < 1 for value in sigma["T_cam_imu_translation_m"])
    assert "refined calibration's formal standard deviations: rotation " in err
    # 3 s of handheld motion: the translation is poorly determined, and the warning says so.
    assert "torchspline fuse: warning: the refined T_cam_imu is poorly determined" in err


@pytest.mark.slow
def test_fuse_command_writes_neither_output_unless_both_can_be(recording, tmp_path, capsys, monkeypatch):
    # The trajectory had been written before the calibration yaml was checked: an unwritable value in it
    # exited 2 with an existing trajectory replaced.
    from torchspline import cli

    output = tmp_path / "trajectory.txt"
    output.write_text("the old trajectory\n")
    fusion_yaml = cli._fusion_yaml
    monkeypatch.setattr(cli, "_fusion_yaml", lambda *args: {**fusion_yaml(*args), "extra": math.nan})
    assert main(fuse_args(recording, output)) == 2
    assert "extra is nan; only finite numbers are written" in capsys.readouterr().err
    assert output.read_text() == "the old trajectory\n" and not (tmp_path / "trajectory-calibration.yaml").exists()


def test_fuse_command_refuses_incomplete_calibrations(recording, tmp_path, capsys):
    camchain = yaml.safe_load((recording / "camchain.yaml").read_text())
    for key, flags, expected in (("T_cam_imu", [], "needs a T_cam_imu"), ("line_delay", ["--rolling-shutter"], "needs cam0's line_delay")):
        broken = {"cam0": {k: v for k, v in camchain["cam0"].items() if k != key}}
        path = tmp_path / f"no-{key}.yaml"
        path.write_text(yaml.safe_dump(broken))
        args = fuse_args(recording, tmp_path / "out.txt", *flags)
        args[args.index("--camera") + 1] = str(path)
        assert main(args) == 2
        assert expected in capsys.readouterr().err
    assert not (tmp_path / "out.txt").exists()


def test_read_fusion_recording_shares_one_time_base(recording):
    found = io.read_fusion_recording(recording / "imu0.csv", recording / "tracks.csv", recording / "camchain.yaml", recording / "imu.yaml")
    assert found.start_ns == 1_600_000_000_000_000_000
    assert float(found.imu.t_s[0]) == 0.0
    assert math.isclose(float(found.frame_t_cam_s[1] - found.frame_t_cam_s[0]), 0.05, abs_tol=1e-9)
    assert len(found.track_ids) == len(found.tracks.reference_t_cam_s)


# Real recordings: a camera that starts with its IMU, and solves that have not settled everywhere.


def test_tracks_referenced_before_the_trajectory_are_anchored_inside_it():
    from torchspline.fuse import _anchored_inside
    from torchspline.sim import euroc_like_rig

    rig = euroc_like_rig(rolling_shutter=False)
    # Landmark 0: referenced at 0.0 s, outside (0.3, 2.0); observed at 0.1 (outside), 0.5 and 0.4 s.
    # Landmark 1: referenced inside, at 0.6 s. Landmark 2: referenced outside, observed outside only.
    # Landmark 3: referenced outside, its earliest inside observation (0.7 s) failed the gate, so 0.9 s.
    # Landmark 4: referenced inside (0.5 s) but its reference failed the gate: anchored on 1.2 s, its
    # earliest consistent observation (with the reference, every observation of it was lost).
    t = torch.tensor([0.1, 0.5, 0.4, 0.8, 2.5, 0.7, 0.9, 1.1, 1.3, 1.2], dtype=F64)
    landmark = torch.tensor([0, 0, 0, 1, 2, 3, 3, 3, 4, 4])
    pixels = torch.arange(20, dtype=F64).reshape(10, 2) + 100.0
    reference_t = torch.tensor([0.0, 0.6, 0.2, 0.05, 0.5], dtype=F64)
    reference_pixels = torch.full((5, 2), 50.0, dtype=F64)
    tracks = FeatureTracks(t, pixels, landmark, reference_t, reference_pixels)
    consistent = torch.tensor([True, True, True, True, True, False, True, True, True, True])
    reference_ok = torch.tensor([True, True, True, True, False])
    anchored, inside = _anchored_inside(tracks, consistent, reference_ok, rig, 0.3, 2.0)
    assert anchored.reference_t_cam_s.tolist() == [0.4, 0.6, 0.2, 0.9, 1.2]
    assert torch.equal(anchored.reference_pixels[0], pixels[2]) and torch.equal(anchored.reference_pixels[3], pixels[6])
    assert torch.equal(anchored.reference_pixels[1], reference_pixels[1]) and torch.equal(anchored.reference_pixels[4], pixels[9])
    # The new references are no longer observations; landmark 2 keeps none; the failed one stays (for the gate).
    assert inside.tolist() == [False, True, False, True, False, True, False, True, True, False]
    assert tracks.reference_t_cam_s.tolist() == [0.0, 0.6, 0.2, 0.05, 0.5]  # the input is left as it was


def test_reprojection_gate_uses_the_median_sigma_and_rejects_beyond_four_of_them():
    # 10 % wrong matches (the first gate's) and 7 px offsets on every 20th good observation, which pass the
    # first gate (15 px) but lie beyond 4 sigma (~5 px). Started at sigma_px = 3, the fusion must estimate
    # the sigma from the median of the inliers' squared errors (chi-square, 2 dof: 2 ln 2 sigma^2), so that
    # the inliers' RMS, a mean, is sqrt(2) sigma (measured 1.38: the gate's tails and the fit's dof); and
    # gate at 4 of them, rejecting most offsets (measured: 18 of 123 kept, where noise pulls them back).
    s = tracks_scenario(duration_s=3.0, seed=1, landmarks=150, pixel_noise_px=1.0, outlier_fraction=0.1)
    pixels = s.observations.pixels.clone()
    near = torch.zeros(len(pixels), dtype=torch.bool)
    near[(~s.outlier).nonzero().flatten()[::20]] = True
    angle = torch.arange(int(near.sum()), dtype=F64)
    pixels[near] += 7.0 * torch.stack([angle.cos(), angle.sin()], -1)
    tracks = dataclasses.replace(s.observations, pixels=pixels)
    fusion = fuse_tracks(s.imu_data, tracks, s.rig, s.imu.noise, sigma_px=3.0)
    assert all(solve.converged for solve in fusion.solves)
    # Mutants measured: no 2 ln 2 1.23, the mean for the median 0.25, the median over rejected ones too 1.31,
    # gated at 4 x the starting sigma 1.83 (every offset kept).
    assert 1.34 < fusion.reprojection_rms_px / fusion.sigma_px < 1.46
    offset = near[fusion.observation_index]
    assert int(fusion.inlier[offset].sum()) < 0.25 * int(offset.sum())
    assert not bool(fusion.inlier[s.outlier[fusion.observation_index]].any())


def test_gate_keeps_frames_whose_observations_mostly_miss():
    from torchspline.fuse import _gated

    # Frame 0.0: one wrong match among four. Frame 0.1: three of four miss (not settled yet). Frame 0.2:
    # an observation the first gate rejected is back within the gate.
    t = torch.tensor([0.0] * 4 + [0.1] * 4 + [0.2] * 2, dtype=F64)
    errors = torch.tensor([0.5, 0.4, 9.0, 0.3, 5.0, 6.0, 0.2, 7.0, 0.1, 0.3], dtype=F64)
    before = torch.tensor([True] * 8 + [True, False])
    kept = _gated(errors, 2.0, t, before)
    assert kept.tolist() == [True, True, False, True, True, True, True, True, True, True]
    errors[4] = math.inf  # behind the camera
    assert _gated(errors, 2.0, t, before)[4]  # an unsettled frame keeps its flags whatever the errors


def test_fuse_tracks_uses_the_tracks_seen_before_the_trajectory_starts():
    """The camera starts with the IMU, and the trajectory 0.3 s later (the initialisation's first
    window): the tracks referenced before it are anchored inside it, not dropped."""
    scenario = tracks_scenario(duration_s=5.0, seed=2, landmarks=250)
    imu, tracks = scenario.imu_data, scenario.observations
    fusion = fuse_tracks(imu, tracks, scenario.rig, scenario.imu.noise, rolling_shutter=True)
    start = float(fusion.trajectory.time_range[0])
    early = tracks.reference_t_cam_s[tracks.landmark[fusion.observation_index]] < start
    # Measured: 53 of the 392 tracks, 8.8 % of the observations used; ATE 12.6 mm.
    assert int(tracks.landmark[fusion.observation_index][early].unique().numel()) > 10
    anchors = tracks.landmark[fusion.observation_index][early].unique()
    with torch.no_grad():
        exposed = fusion.rig.exposure_time(fusion.tracks.reference_t_cam_s[anchors], fusion.tracks.reference_pixels[anchors, 1])
    assert bool((exposed > start).all())
    t_imu, estimate = frame_poses(fusion, torch.unique(tracks.t_cam_s))
    with torch.no_grad():
        truth = scenario.trajectory.evaluate(t_imu, derivatives=0).pose
    assert align_positions(estimate[:, :3, 3], truth[:, :3, 3]).rms_m < 0.02


def test_fuse_command_checks_its_outputs_and_truth_before_the_fusion(recording, tmp_path, capsys):
    output = tmp_path / "trajectory.txt"
    cases = [
        (fuse_args(recording, output, "--calibration-output", str(output)), "names the same file"),
        (fuse_args(recording, recording / "tracks.csv"), "is also an input"),
        (fuse_args(recording, output, "--plot", str(tmp_path / "plot.tmp")), "expected an image suffix"),
        (fuse_args(recording, output, "--truth", str(tmp_path / "missing.txt")), "missing.txt: no such file"),
        (fuse_args(recording, output, "--truth", str(recording / "imu0.csv")), "imu0.csv"),
    ]
    for args, expected in cases:
        assert main(args) == 2
        err = capsys.readouterr().err
        assert expected in err and "fused in" not in err, err
    assert not output.exists() and not (tmp_path / "trajectory-calibration.yaml").exists()
    with pytest.raises(SystemExit) as caught:
        main(fuse_args(recording, output, "--sigma-px", "0"))
    assert caught.value.code == 2 and "argument --sigma-px: expected a positive finite number" in capsys.readouterr().err


@pytest.mark.parametrize("sigma_px", [0.0, -1.0, math.nan])
def test_fuse_tracks_refuses_a_pixel_sigma_that_is_not_positive(sigma_px):
    # 0 and NaN made the first solve's cost non-finite (skipped, with a warning); -1 gave +1's answer.
    scenario = tracks_scenario(duration_s=1.0, landmarks=40, seed=2)
    with pytest.raises(TorchsplineError, match="sigma_px must be a positive number of pixels"):
        fuse_tracks(scenario.imu_data, scenario.observations, scenario.rig, scenario.imu.noise, sigma_px=sigma_px)


def test_fuse_tracks_and_calibrate_refuse_a_gravity_magnitude_that_is_not_positive():
    from torchspline.calibration import calibrate_camera_imu
    from torchspline.sim import camera_imu_scenario

    scenario = tracks_scenario(duration_s=1.0, landmarks=40, seed=2)
    with pytest.raises(TorchsplineError, match="gravity_magnitude must be a positive number"):
        fuse_tracks(scenario.imu_data, scenario.observations, scenario.rig, scenario.imu.noise, gravity_magnitude=-9.81)
    s = camera_imu_scenario(duration_s=4.0, rolling_shutter=False)
    with pytest.raises(TorchsplineError, match="gravity_magnitude must be a positive number"):
        calibrate_camera_imu(s.imu_data, s.observations, s.rig.camera, s.imu.noise, gravity_magnitude=-9.81)


@pytest.mark.slow
def test_a_truth_that_misses_the_estimate_writes_no_output(recording, tmp_path, capsys):
    truth = io.read_poses(recording / "truth_trajectory.txt")
    shifted = tmp_path / "shifted.txt"
    io.write_tum(shifted, (truth.t_ns - truth.t_ns[0]).to(torch.float64) * 1e-9 + 100.0, truth.T_world_body, start_ns=int(truth.t_ns[0]))
    output = tmp_path / "trajectory.txt"
    output.write_text("an earlier result\n")
    assert main(fuse_args(recording, output, "--truth", str(shifted))) == 2
    assert "expected at least 3 poses within 10 ms" in capsys.readouterr().err
    assert output.read_text() == "an earlier result\n" and not (tmp_path / "trajectory-calibration.yaml").exists()


@pytest.mark.slow
def test_landmarks_near_infinity_stay_in_the_fusion(monkeypatch):
    # 60 % of the landmarks 0.5-1 km away (a window onto the outside): noise had stepped 144 of their
    # inverse depths below 0, where their residuals are not valid and vanish, and 1889 of the 8309
    # observations were lost as rejected (ATE 5.2 mm). The steps are projected onto rho >= 0 now:
    # measured 12 rejected, ATE 3.6 mm. (The review's scenario.)
    from torchspline import sim_tracks

    room = sim_tracks.room_landmarks

    def with_far_ones(count, *, generator=None, dtype=torch.float64):
        points = room(count, generator=generator, dtype=dtype)
        n = int(0.6 * count)
        azimuth = torch.rand(n, generator=generator, dtype=dtype) * 2 * math.pi
        elevation = (torch.rand(n, generator=generator, dtype=dtype) - 0.5) * 0.6
        distance = 500.0 * (1 + torch.rand(n, generator=generator, dtype=dtype))
        points[:n] = torch.stack(
            [
                distance * azimuth.cos() * elevation.cos(),
                distance * azimuth.sin() * elevation.cos(),
                1.5 + distance * elevation.sin(),
            ],
            -1,
        )
        return points

    monkeypatch.setattr(sim_tracks, "room_landmarks", with_far_ones)
    scenario = sim_tracks.tracks_scenario(duration_s=4.0, seed=1, max_depth_m=1e9)
    far = scenario.landmarks_world[scenario.track_landmark].norm(dim=-1) > 50
    assert int(far.sum()) > 300
    fusion = fuse_tracks(scenario.imu_data, scenario.observations, scenario.rig, scenario.imu.noise)
    assert bool((fusion.inverse_depth >= 0).all())
    assert int((~fusion.inlier).sum()) < 0.01 * fusion.inlier.numel()
    assert ate_mm(scenario, fusion) < 4.5
