"""IMU against motion capture: the batched solve, sequential == batched, the command line and its bad input."""

from __future__ import annotations

import dataclasses
import math
import shutil
from types import SimpleNamespace

import pytest
import torch
import yaml
from helpers import masked_garbage, torch_code_only

from torchspline import MocapSequence, SE3Spline, _native, calibrate_imu_to_mocap, mocap, residuals
from torchspline.cli import main
from torchspline.errors import InitialisationError
from torchspline.fit import fit_pose_spline
from torchspline.initialisation import initialise_imu_on_trajectory, initialise_imus_on_trajectories
from torchspline.lie import exp_se3, log_so3
from torchspline.sim import mocap_scenario, write_mocap_scenario


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    return math.degrees(math.acos(float(torch.nn.functional.cosine_similarity(a, b, dim=0).clamp(-1, 1))))


def check_against_truth(result, scenario, *, rotation_deg=0.1, translation_mm=5.0, timeshift_ms=0.3):
    truth = scenario.imu
    error = torch.linalg.inv(truth.T_body_imu().detach()) @ result.T_body_imu
    assert log_so3(error[:3, :3]).norm().item() * 180 / math.pi < rotation_deg
    assert error[:3, 3].norm().item() * 1e3 < translation_mm
    assert abs(result.timeshift_poses_imu - truth.timeshift.item()) * 1e3 < timeshift_ms
    assert (result.gyroscope_bias - truth.gyroscope_bias.value.detach()).norm() < 5e-4
    assert (result.accelerometer_bias - truth.accelerometer_bias.value.detach()).norm() < 2e-2
    assert angle_deg(result.gravity_world, truth.gravity().detach()) < 0.1
    # Residuals at the noise level: the discrete sigmas are 0.0024 rad/s and 0.028 m/s^2.
    assert result.gyroscope_rms < 1.2 * truth.noise.gyroscope_sigma
    assert result.accelerometer_rms < 1.2 * truth.noise.accelerometer_sigma
    assert result.solver.converged


@pytest.fixture(scope="module")
def scenarios():
    return [mocap_scenario(duration_s=8.0, seed=1), mocap_scenario(duration_s=6.0, seed=2)]


@pytest.fixture(scope="module")
def batched(scenarios):
    # One batch of both (padding and masks), though 6 s is short of 0.8 of 8 s in rows.
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(mocap, "_BATCH_LENGTH_RATIO", 0.0)
        return calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05)


def test_batched_fit_recovers_each_sequence_from_the_data(scenarios, batched):
    # Different lengths (8 s and 6 s): padding and masks; every unknown started from the data.
    assert len(batched) == 2
    for result, scenario in zip(batched, scenarios):
        assert abs(result.initial.timeshift_body_imu - scenario.imu.timeshift.item()) < 5e-3
        check_against_truth(result, scenario)


def test_sequential_gives_the_batched_answers(scenarios, batched):
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    sequential = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05, batched=False)
    for a, b in zip(batched, sequential):
        assert torch.allclose(a.T_body_imu, b.T_body_imu, atol=1e-8)
        assert abs(a.timeshift_poses_imu - b.timeshift_poses_imu) < 1e-9
        assert torch.allclose(a.accelerometer_bias, b.accelerometer_bias, atol=1e-8)
        assert a.solver.iterations == b.solver.iterations
        # The padded batch's standard deviations are each sequence's own (padding knots held).
        for name, value in a.standard_deviations.items():
            assert torch.allclose(value, b.standard_deviations[name], rtol=1e-8), name


def test_the_formal_standard_deviations_match_the_errors_over_simulated_sequences():
    # 8 simulated 10 s sequences batched: the errors of T_body_imu and the time shift over their formal
    # standard deviations, RMS 0.86 over the 56 values (the 95 % range of a chi-square's for 56 is
    # 0.81-1.18); sigmas off by 1.41 would give 0.61 or 1.21.
    from torchspline.lie import log_so3

    scenarios = [mocap_scenario(duration_s=10.0, seed=seed) for seed in range(8)]
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    ratios = []
    for scenario, result in zip(scenarios, calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise)):
        truth, sigma = scenario.imu.T_body_imu().detach(), result.standard_deviations
        rotation = log_so3(truth[:3, :3] @ result.T_body_imu[:3, :3].mT)
        ratios += [
            rotation / sigma["T_body_imu_rotation_rad"],
            (result.T_body_imu[:3, 3] - truth[:3, 3]) / sigma["T_body_imu_translation_m"],
        ]
        shift = torch.tensor([result.timeshift_poses_imu - scenario.imu.timeshift.item()], dtype=torch.float64)
        ratios.append(shift / sigma["timeshift_poses_imu_s"])
        assert sigma["gyroscope_bias_rad_s"].shape == (3,) and sigma["accelerometer_bias_m_s2"].shape == (3,)
    rms = float(torch.cat(ratios).square().mean().sqrt())
    print(f"mocap: errors over formal standard deviations, RMS of 56 values: {rms:.3f}")
    assert 0.7 < rms < 1.15, rms


@pytest.mark.parametrize("lengths", ["equal", "padded"])
def test_a_sequence_whose_steps_leave_its_spline_leaves_the_other_as_alone(lengths):
    # Sequence 0's IMU samples run to 2 ms before its spline's end and its time shift starts 20 ms
    # off, so its steps keep asking for times past its end (rejected, alone). In a batch that must
    # reject its steps only, not the other sequence's (before: the batch's cost was inf for all);
    # and with a shorter sequence 0 padded to the other's length, past its own end, not the padding.
    from torchspline.records import ImuMeasurements

    scenarios = [mocap_scenario(duration_s=4.0, seed=seed) for seed in (1, 2)]
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    n = int((sequences[0].t_poses_s < sequences[0].t_poses_s[0] + 3.5).sum())
    for i in range(2 if lengths == "equal" else 1):
        sequences[i] = MocapSequence(sequences[i].imu, sequences[i].t_poses_s[:n], sequences[i].T_world_body[:n])
    prepared = mocap._prepare(sequences, 0.05, [0, 1], batched=False)
    first, imu = prepared[0], sequences[0].imu
    begin, end = first.spline.time_range
    initial = dataclasses.replace(first.initial, timeshift_body_imu=first.initial.timeshift_body_imu + 0.02)
    t_imu = imu.t_s - sequences[0].t_poses_s[0]
    keep = (t_imu - initial.timeshift_body_imu > begin + 0.1) & (t_imu - initial.timeshift_body_imu < end - 0.002)
    samples = ImuMeasurements(t_imu[keep], imu.gyroscope[keep].double(), imu.accelerometer[keep].double())
    prepared[0] = mocap._Prepared(first.spline, initial, samples, first.t_poses_s, first.T_world_body)
    settings = (scenarios[0].imu.noise, 0.05, 1e-4, 1e-3, 9.80665, 20, 2, None)
    together = mocap._solve(prepared, *settings)
    alone = [mocap._solve([p], *settings)[0] for p in prepared]
    assert alone[0].solver.rejected > 10 and alone[1].solver.converged  # the case this test is about
    for a, b in zip(together, alone):
        assert (a.solver.rejected, a.solver.iterations, a.solver.converged) == (b.solver.rejected, b.solver.iterations, b.solver.converged)
        assert torch.allclose(a.T_body_imu, b.T_body_imu, atol=1e-9)
        assert abs(a.timeshift_poses_imu - b.timeshift_poses_imu) < 1e-9


def test_the_torch_code_gives_the_c_loops_answers(scenarios, batched, monkeypatch):
    # Without the C loops (TORCHSPLINE_NATIVE=0) the batched fit runs the torch code that a CUDA device
    # runs (the loops apply to CPU tensors only): the same iterations and answers.
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    monkeypatch.setattr(mocap, "_BATCH_LENGTH_RATIO", 0.0)
    torch_code_only(monkeypatch)
    eager = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05)
    for a, b in zip(batched, eager):
        assert a.solver.iterations == b.solver.iterations
        assert torch.allclose(a.T_body_imu, b.T_body_imu, atol=1e-9)
        assert abs(a.timeshift_poses_imu - b.timeshift_poses_imu) < 1e-11
        for name in ("gyroscope_bias", "accelerometer_bias", "gravity_world"):
            assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-9)


def test_batches_group_sequences_of_similar_lengths(scenarios, batched, monkeypatch):
    lengths = [100, 85, 79, 200, 170, 50]  # rows: IMU samples + poses
    fake = [SimpleNamespace(imu=SimpleNamespace(t_s=torch.zeros(n - 10), mask=None), t_poses_s=torch.zeros(10)) for n in lengths]
    assert mocap._similar_lengths(fake) == [[3, 4], [0, 1], [2], [5]]
    fake[1].imu.mask = torch.arange(75) >= 20  # 65 rows present: with the 79, not the 100
    assert mocap._similar_lengths(fake) == [[3, 4], [0], [1, 2], [5]]
    # The progress bar's total: each of the 4 solves (or 6, one after another) 2 x 5 + 20 iterations at most.
    assert mocap.progress_total(fake) == 4 * 30 and mocap.progress_total(fake, batched=False) == 6 * 30
    assert mocap.progress_total(fake, max_iterations=3, noise_rounds=1) == 4 * 6
    # 8 s and 6 s (0.75 of the rows) in batches of their own, in input order, with the one batch's answers.
    solved = []
    solve = mocap._solve
    monkeypatch.setattr(mocap, "_solve", lambda prepared, *args: solved.append(len(prepared)) or solve(prepared, *args))
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    calls = []
    grouped = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05, progress=lambda i, cost: calls.append(i))
    assert solved == [1, 1]
    assert len(calls) <= mocap.progress_total(sequences) == 60
    for a, b in zip(batched, grouped):
        assert torch.allclose(a.T_body_imu, b.T_body_imu, atol=1e-8)
        assert abs(a.timeshift_poses_imu - b.timeshift_poses_imu) < 1e-9
        assert a.imu_samples_used == b.imu_samples_used


def test_loose_early_rounds_give_the_tight_answers(scenarios, batched, monkeypatch):
    # The noise rounds before the last stop at a relative decrease of 1e-7: every round at 1e-10 gives
    # the same calibration (far below its errors, ~1e-3) in more iterations.
    monkeypatch.setattr(mocap, "_ROUND_TOLERANCE", 1e-10)
    monkeypatch.setattr(mocap, "_BATCH_LENGTH_RATIO", 0.0)
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    tight = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05)
    for a, b in zip(batched, tight):
        assert torch.allclose(a.T_body_imu, b.T_body_imu, atol=1e-8)
        assert abs(a.timeshift_poses_imu - b.timeshift_poses_imu) < 1e-8
        assert torch.allclose(a.gyroscope_bias, b.gyroscope_bias, atol=1e-8)
        assert a.noise_inflation == pytest.approx(b.noise_inflation, rel=1e-6)
        assert a.solver.iterations < b.solver.iterations


def test_noise_rounds_take_at_most_their_iterations_and_the_last_round_the_rest(scenarios, batched, monkeypatch):
    # The rounds before the last only set the inflation; capped at 2 iterations here (5 by default),
    # the last round still converges to the same calibration.
    limits = []
    original = mocap.levenberg_marquardt

    def recording(*args, max_iterations, **kwargs):
        limits.append(max_iterations)
        return original(*args, max_iterations=max_iterations, **kwargs)

    monkeypatch.setattr(mocap, "levenberg_marquardt", recording)
    monkeypatch.setattr(mocap, "_ROUND_ITERATIONS", 2)
    monkeypatch.setattr(mocap, "_BATCH_LENGTH_RATIO", 0.0)
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    capped = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, knot_spacing_s=0.05, max_iterations=30)
    assert limits == [2, 2, 30]
    for a, b in zip(batched, capped):
        assert b.solver.converged
        assert torch.allclose(a.T_body_imu, b.T_body_imu, atol=1e-6)
        assert abs(a.timeshift_poses_imu - b.timeshift_poses_imu) < 1e-6


def test_batched_initialisation_equals_one_sequence_at_a_time(scenarios):
    # One pose fit with padding and masks, and the offset search of both sequences in lockstep.
    t_rel = [s.t_poses_s - s.t_poses_s[0] for s in scenarios]
    length = max(t.shape[0] for t in t_rel)
    mask = torch.stack([torch.arange(length) < t.shape[0] for t in t_rel])
    pad = lambda x: torch.cat([x, x[:1].expand(length - x.shape[0], *x.shape[1:])])  # noqa: E731
    batched_spline, _ = fit_pose_spline(
        torch.stack([pad(t) for t in t_rel]), torch.stack([pad(s.T_world_body) for s in scenarios]), 0.05, mask=mask, t0=0.0
    )
    alone = [fit_pose_spline(t, s.T_world_body, 0.05, t0=0.0)[0] for t, s in zip(t_rel, scenarios)]
    assert alone[1].num_knots < batched_spline.num_knots  # the shorter sequence leaves knots unreached
    views = [SE3Spline(batched_spline.reference_poses[b, : a.num_knots], 0.05, 0.0) for b, a in enumerate(alone)]
    imu = [(s.imu_data.t_s - s.t_poses_s[0], s.imu_data.gyroscope, s.imu_data.accelerometer) for s in scenarios]
    together = initialise_imus_on_trajectories(views, *map(list, zip(*imu)), knot_spacing_s=0.05, batched_trajectory=batched_spline)
    for view, spline, (t, gyroscope, accelerometer), start, scenario in zip(views, alone, imu, together, scenarios):
        assert (view.reference_poses - spline.reference_poses).abs().max() < 1e-12
        single = initialise_imu_on_trajectory(spline, t, gyroscope, accelerometer, knot_spacing_s=0.05)
        assert abs(start.timeshift_body_imu - single.timeshift_body_imu) < 1e-9
        assert abs(start.timeshift_body_imu - scenario.imu.timeshift.item()) < 5e-3
        assert (start.R_body_imu - single.R_body_imu).abs().max() < 1e-9
        assert (start.gravity_world - single.gravity_world).abs().max() < 1e-8
    # Errors name the sequence they come from.
    far = (imu[1][0] + 100.0, imu[1][1], imu[1][2])
    with pytest.raises(InitialisationError, match="^sequence 1: expected two non-constant signals"):
        initialise_imus_on_trajectories(
            views,
            *map(list, zip(imu[0], far)),
            knot_spacing_s=0.05,
            batched_trajectory=batched_spline,
            labels=["sequence 0: ", "sequence 1: "],
        )


def test_a_narrow_offset_range_is_searched_at_a_finer_grid(scenarios):
    # The correlation's grid (a fifth of the 5 ms samples) is finer where the searched range is
    # narrower than two grid steps: the error then names the range, not the grid.
    s = scenarios[0]
    t = s.t_poses_s - s.t_poses_s[0]
    spline, _ = fit_pose_spline(t, s.T_world_body, 0.05, t0=0.0)
    imu = (s.imu_data.t_s - s.t_poses_s[0], s.imu_data.gyroscope, s.imu_data.accelerometer)
    assert abs(s.imu.timeshift.item()) > 2e-3  # outside the range searched below
    with pytest.raises(InitialisationError, match="edge of the searched offsets"):
        initialise_imu_on_trajectory(spline, *imu, knot_spacing_s=0.05, max_offset_s=1.5e-3)


def test_samples_masked_absent_are_left_out(scenarios):
    # Nonsense in every 7th IMU sample of the 6 s sequence, masked absent: the answer without them.
    s = scenarios[1]
    masked, removed = masked_garbage(s.imu_data)
    got, expected = (
        calibrate_imu_to_mocap([MocapSequence(imu, s.t_poses_s, s.T_world_body)], s.imu.noise, knot_spacing_s=0.05)[0]
        for imu in (masked, removed)
    )
    # Equal inputs, equal answers up to rounding (kernels may round differently by the data's alignment).
    assert torch.allclose(got.T_body_imu, expected.T_body_imu, rtol=0.0, atol=1e-12)
    assert abs(got.timeshift_poses_imu - expected.timeshift_poses_imu) < 1e-13
    assert got.gyroscope_rms == pytest.approx(expected.gyroscope_rms, rel=1e-10)
    check_against_truth(got, s)


def test_mocap_rejects_bad_arguments(scenarios):
    sequence = MocapSequence(scenarios[0].imu_data, scenarios[0].t_poses_s, scenarios[0].T_world_body)
    with pytest.raises(ValueError, match="at least one"):
        calibrate_imu_to_mocap([], scenarios[0].imu.noise)
    with pytest.raises(ValueError, match="knot_spacing_s must be a positive"):
        calibrate_imu_to_mocap([sequence], scenarios[0].imu.noise, knot_spacing_s=0.0)
    # Refused before the initialisation: these had raised AttributeError (the noise after it).
    with pytest.raises(ValueError, match="noise must be an ImuNoise .*got dict"):
        calibrate_imu_to_mocap([sequence], {"update_rate": 200.0})
    with pytest.raises(ValueError, match="must be MocapSequence records, got tuple at position 1"):
        calibrate_imu_to_mocap([sequence, (sequence.imu, sequence.t_poses_s, sequence.T_world_body)], scenarios[0].imu.noise)
    # A negative gravity magnitude was fitted and called converged (a time shift of -19.7 ms for 7.9,
    # T_body_imu 2.3 deg off); noise_rounds = -1 raised an IndexError after the initialisation.
    bad = [
        ({"gravity_magnitude": -9.80665}, "gravity_magnitude must be a positive"),
        ({"noise_rounds": -1}, "noise_rounds must be an int >= 0"),
    ]
    bad += [({"max_iterations": 0}, "max_iterations must be an int >= 1"), ({"noise_rounds": 1.5}, "noise_rounds must be an int")]
    for options, message in bad:
        with pytest.raises(ValueError, match=message):
            calibrate_imu_to_mocap([sequence], scenarios[0].imu.noise, **options)
    with pytest.raises(ValueError, match="noise_rounds must be an int >= 0"):
        mocap.progress_total([sequence], noise_rounds=-1)
    import numpy

    assert mocap.progress_total([sequence], max_iterations=numpy.int64(20), noise_rounds=numpy.int32(2)) == 30  # numpy's ints are ints


def test_an_offset_beyond_max_offset_s_is_refused_and_found_when_widened(scenarios):
    # The IMU clock 1.7 s before the poses': refused at the default 0.5 s (it came back as +0.17 s),
    # found with max_offset_s = 2 s, through calibrate_imu_to_mocap.
    from torchspline.records import ImuMeasurements

    s = scenarios[1]
    imu = ImuMeasurements(s.imu_data.t_s - 1.7, s.imu_data.gyroscope, s.imu_data.accelerometer)
    sequence = MocapSequence(imu, s.t_poses_s, s.T_world_body)
    with pytest.raises(InitialisationError, match=r"^sequence 0: .*peaks at d = -1\.69"):
        calibrate_imu_to_mocap([sequence], s.imu.noise, knot_spacing_s=0.05)
    (found,) = calibrate_imu_to_mocap([sequence], s.imu.noise, knot_spacing_s=0.05, max_offset_s=2.0)
    assert found.timeshift_poses_imu == pytest.approx(s.imu.timeshift.item() - 1.7, abs=3e-4)


def test_offset_ranges_below_a_millisecond_are_refused_and_huge_ones_cost_nothing_more(scenarios):
    # 1e-5 s took 3.4 GB for 10 s of data (the correlation's grid at half the range), 1e9 s asked for
    # terabytes (lags far beyond the signals' spans); the latter now equals the recording's span.
    s = scenarios[1]
    sequence = MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body)
    with pytest.raises(InitialisationError, match=r"max_offset_s must be at least 0\.001 s, got 1e-05"):
        calibrate_imu_to_mocap([sequence], s.imu.noise, knot_spacing_s=0.05, max_offset_s=1e-5)
    (default,) = calibrate_imu_to_mocap([sequence], s.imu.noise, knot_spacing_s=0.05)
    (wide,) = calibrate_imu_to_mocap([sequence], s.imu.noise, knot_spacing_s=0.05, max_offset_s=1e9)
    assert wide.timeshift_poses_imu == pytest.approx(default.timeshift_poses_imu, abs=1e-9)
    assert torch.allclose(wide.T_body_imu, default.T_body_imu, atol=1e-9)


def test_a_correlation_far_from_the_aligned_offset_says_what_may_help(scenarios, monkeypatch):
    # The search around the correlation's offset is the initialisation's own (50 ms): its message
    # names what a caller can change (max_offset_s, the recording), not a search_s it cannot pass.
    from torchspline import initialisation

    first = initialisation._first_offset
    monkeypatch.setattr(initialisation, "_first_offset", lambda *args: first(*args) + 0.2)
    s = scenarios[1]
    with pytest.raises(InitialisationError, match=r"^sequence 0: .* than 0\.05 s from the [+-]0\.\d{4} s .*max_offset_s") as error:
        calibrate_imu_to_mocap([MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body)], s.imu.noise, knot_spacing_s=0.05)
    assert "search_s" not in str(error.value)


def test_mocap_names_a_non_finite_sample(scenarios):
    # A NaN reading or pose is refused up front, naming the sequence and the row (it used to surface
    # as a RuntimeError from lstsq or a failed Cholesky); a NaN reading masked absent is left out.
    from torchspline.records import ImuMeasurements

    s = scenarios[1]
    good = MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body)
    accelerometer = s.imu_data.accelerometer.clone()
    accelerometer[17, 1] = float("nan")
    nan_reading = ImuMeasurements(s.imu_data.t_s, s.imu_data.gyroscope, accelerometer)
    poses = s.T_world_body.clone()
    poses[5, 0, 3] = float("nan")
    with pytest.raises(ValueError, match=r"^sequence 1: IMU sample 17 is not finite .*expected finite samples"):
        calibrate_imu_to_mocap([good, MocapSequence(nan_reading, s.t_poses_s, s.T_world_body)], s.imu.noise)
    with pytest.raises(ValueError, match=r"^sequence 0: pose 5 is not finite"):
        calibrate_imu_to_mocap([MocapSequence(s.imu_data, s.t_poses_s, poses)], s.imu.noise)
    present = torch.ones_like(s.imu_data.t_s, dtype=torch.bool)
    present[17] = False
    mocap._check_finite(0, MocapSequence(dataclasses.replace(nan_reading, mask=present), s.t_poses_s, s.T_world_body))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mocap")
    first = write_mocap_scenario(mocap_scenario(duration_s=6.0, seed=3), folder / "a", poses_format="tum")
    second = write_mocap_scenario(mocap_scenario(duration_s=7.0, seed=4), folder / "b", poses_format="euroc")
    return folder, first, second


def test_cli_mocap_one_and_several_pairs(files):
    folder, (imu_a, poses_a, config, truth_a, _), (imu_b, poses_b, _, truth_b, _) = files
    one = folder / "one.yaml"
    assert main(["mocap", "--imu", str(imu_a), "--poses", str(poses_a), "--imu-config", str(config), "--output", str(one)]) == 0
    document = yaml.safe_load(one.read_text())
    for key in ("T_body_imu", "timeshift_poses_imu", "gyroscope_bias", "accelerometer_bias", "gravity_world"):
        assert key in document["imu0"]
    truth = yaml.safe_load(truth_a.read_text())["imu0"]
    error = torch.linalg.inv(torch.tensor(truth["T_body_imu"])) @ torch.tensor(document["imu0"]["T_body_imu"])
    assert error[:3, 3].norm() < 5e-3 and log_so3(error[:3, :3]).norm() < math.radians(0.1)
    assert abs(document["imu0"]["timeshift_poses_imu"] - truth["timeshift_poses_imu"]) < 1e-3  # 6 s of data
    sigma = document["solver"]["standard_deviations"]
    names = {
        "T_body_imu_rotation_rad",
        "T_body_imu_translation_m",
        "timeshift_poses_imu_s",
        "gyroscope_bias_rad_s",
        "accelerometer_bias_m_s2",
    }
    assert set(sigma) == names and len(sigma["T_body_imu_translation_m"]) == 3 and 0 < sigma["timeshift_poses_imu_s"] < 1e-3

    several = folder / "several.yaml"
    pairs = ["--imu", str(imu_a), "--poses", str(poses_a), "--imu", str(imu_b), "--poses", str(poses_b)]
    assert main(["mocap", *pairs, "--imu-config", str(config), "--output", str(several)]) == 0
    sequences = yaml.safe_load(several.read_text())["sequences"]
    assert len(sequences) == 2
    assert torch.allclose(torch.tensor(sequences[0]["imu0"]["T_body_imu"]), torch.tensor(document["imu0"]["T_body_imu"]), atol=1e-8)
    truth = yaml.safe_load(truth_b.read_text())["imu0"]  # the EuRoC-format poses of the second pair
    assert abs(sequences[1]["imu0"]["timeshift_poses_imu"] - truth["timeshift_poses_imu"]) < 1e-3
    assert sequences[1]["imu0"]["gyroscope_bias"] == pytest.approx(truth["gyroscope_bias"], abs=5e-4)
    sequential = folder / "sequential.yaml"
    assert main(["mocap", *pairs, "--imu-config", str(config), "--output", str(sequential), "--sequential"]) == 0
    for a, b in zip(yaml.safe_load(sequential.read_text())["sequences"], sequences, strict=True):  # --sequential: the same answers
        assert torch.allclose(torch.tensor(a["imu0"]["T_body_imu"]), torch.tensor(b["imu0"]["T_body_imu"]), atol=1e-8)
        assert a["imu0"]["timeshift_poses_imu"] == pytest.approx(b["imu0"]["timeshift_poses_imu"], abs=1e-9)


def test_cli_mocap_bad_input(files, tmp_path, capsys):
    folder, (imu_a, poses_a, config, *_), _ = files
    out = tmp_path / "out.yaml"
    out.write_text("keep me\n")
    # Unpaired inputs.
    assert (
        main(
            ["mocap", "--imu", str(imu_a), "--imu", str(imu_a), "--poses", str(poses_a), "--imu-config", str(config), "--output", str(out)]
        )
        == 2
    )
    assert "as many --poses as --imu" in capsys.readouterr().err
    # Poses that do not overlap the IMU in time.
    late = tmp_path / "late.txt"
    late.write_text("".join(f"{1.7e9 + 0.01 * i:.3f} 0 0 0 0 0 0 1\n" for i in range(20)))
    assert main(["mocap", "--imu", str(imu_a), "--poses", str(late), "--imu-config", str(config), "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert "late.txt" in err and "overlap" in err and "Traceback" not in err
    # A broken poses file names the file and line.
    broken = tmp_path / "broken.txt"
    broken.write_text("1.0 0 0 0 0 0 0 1\n1.1 0 0 zero 0 0 0 1\n")
    assert main(["mocap", "--imu", str(imu_a), "--poses", str(broken), "--imu-config", str(config), "--output", str(out)]) == 2
    err = capsys.readouterr().err
    assert "broken.txt" in err and "line 2" in err
    # A device this machine does not have (this CPU build has no CUDA), and one torch does not know; meta
    # (no data: Tensor.item() had ended in a traceback), and mps off a Mac (a page of dispatcher text).
    absent = ([] if torch.cuda.is_available() else ["cuda"]) + ([] if torch.backends.mps.is_available() else ["mps"])
    for device in absent + ["banana", "meta"]:
        command = ["mocap", "--imu", str(imu_a), "--poses", str(poses_a), "--imu-config", str(config), "--output", str(out)]
        assert main([*command, "--device", device]) == 2
        err = capsys.readouterr().err
        assert f"--device {device}: expected a device this machine has" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1, err
    assert out.read_text() == "keep me\n"


def test_closed_form_terms_give_the_forward_mode_system(monkeypatch):
    # The mocap solve's pose and IMU terms are ClosedFormTerms: at the second round's state of a
    # batch of two sequences of different lengths (padding, inflated sigmas, every global away from
    # its start), their normal equations equal those of forward mode through the same terms.
    from torchspline._term_linearisation import ClosedFormTerm
    from torchspline.solvers import lm

    captured = []
    original = lm._linearise
    monkeypatch.setattr(lm, "_linearise", lambda *args, **kwargs: captured.append(args) or original(*args, **kwargs))
    scenarios = [mocap_scenario(duration_s=6.0, seed=0), mocap_scenario(duration_s=5.0, seed=2)]
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise, max_iterations=1, noise_rounds=1)
    objective, spline, terms, globals_ = captured[-1]
    assert spline.batch_shape == (2,) and all(isinstance(t, ClosedFormTerm) for t in terms)
    assert float(objective.imu.body_imu_tangent.detach().abs().max()) > 0
    with torch.no_grad():
        got = original(objective, spline, terms, globals_)
        expected = original(objective, spline, [t.residuals for t in terms], globals_)
    for a, b in zip((got[0].band, *got[1:3]), (expected[0].band, *expected[1:3])):  # band, border, corner
        assert (a - b).abs().max() <= 1e-13 * b.abs().max()
    # The gradients J^T r near the optimum are small sums of large terms: the Jacobians' last-bit
    # differences show at about 1e-13 of them.
    for a, b in zip(got[3:5], expected[3:5]):
        assert (a - b).abs().max() <= 1e-11 * b.abs().max()


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
@pytest.mark.parametrize("error", ["random", "small", "near_pi"])
def test_native_pose_rows_equal_the_torch_code(error, monkeypatch):
    # The pose term's weighted residuals and Jacobians by the C loop against the torch code: rotation
    # errors of about 0.5 rad (J_r^-1's closed form), 1e-6 rad (its series and log's small-angle
    # branch) and pi - 1e-4 rad (log's near-pi axis), with weights that hold zeros.
    gen = torch.Generator().manual_seed(11)
    batch, rows = 2, 40
    measured = exp_se3(torch.randn(batch, rows, 6, generator=gen, dtype=torch.float64))
    axis = torch.nn.functional.normalize(torch.randn(batch, rows, 3, generator=gen, dtype=torch.float64), dim=-1)
    angle = {"random": 0.5, "small": 1e-6, "near_pi": math.pi - 1e-4}[error]
    delta = torch.cat([0.01 * torch.randn(batch, rows, 3, generator=gen, dtype=torch.float64), angle * axis], -1)
    pose = measured @ exp_se3(delta)
    weight = torch.rand(batch, rows, 6, generator=gen, dtype=torch.float64)
    weight[0, :5] = 0.0
    sigmas = (5e-4, 2e-3)
    with torch.no_grad():
        native = [residuals.pose_rows(pose, measured, weight, sigmas, jacobians) for jacobians in (False, True)]
        monkeypatch.setenv("TORCHSPLINE_NATIVE", "0")
        eager = [residuals.pose_rows(pose, measured, weight, sigmas, jacobians) for jacobians in (False, True)]
        monkeypatch.delenv("TORCHSPLINE_NATIVE")
    assert native[0][1] is None and eager[0][1] is None
    for got, want in [(native[0][0], eager[0][0]), *zip(native[1], eager[1])]:
        assert got.shape == want.shape
        assert (got - want).abs().max() <= 1e-12 * want.abs().max()
    rotation = native[1][0][..., 3:] / weight[..., 3:].clamp_min(1e-300) * sigmas[1]
    assert bool(((rotation.norm(dim=-1) - angle).abs()[weight[..., 3:].amin(-1) > 0] < 1e-9).all())
    with pytest.raises(ValueError, match="expected a tensor of shape"):
        _native.pose_residuals(pose[:, :-1], measured, weight, sigmas, True)


def test_a_three_second_dropout_of_the_poses_is_calibrated_through():
    # Markers occluded for 3 s of 10: the pose spline's knots in the gap had started at the nearest pose
    # (a step mid-gap, a 9 rad/s spike of angular velocity), and the IMU initialisation refused the
    # sequence ("the magnitudes correlate poorly"); now 0.006 deg, 1.4 mm and 0.14 ms from the truth.
    scenario = mocap_scenario(duration_s=10.0, seed=2)
    keep = (scenario.t_poses_s < 3.0) | (scenario.t_poses_s > 6.0)
    sequence = MocapSequence(scenario.imu_data, scenario.t_poses_s[keep], scenario.T_world_body[keep])
    (result,) = calibrate_imu_to_mocap([sequence], scenario.imu.noise)
    check_against_truth(result, scenario)


def test_a_world_frame_far_from_the_poses_gives_the_same_calibration():
    # Poses in UTM-like coordinates (an RTK-GNSS ground truth): the answers do not depend on the world's
    # origin, but a control pose's left increment turns it about that origin. 100 km away the fit had
    # ended unconverged with a gyroscope RMS of 0.026 rad/s (the noise: 0.0024) and T_body_imu 0.033 deg
    # and 8.1 mm off; now it is the fit at the origin's, to 1e-9.
    scenario = mocap_scenario(duration_s=6.0, seed=1)
    far = torch.eye(4, dtype=torch.float64)
    far[:3, 3] = torch.tensor([1e5, -2e5, 300.0], dtype=torch.float64)
    sequences = [
        MocapSequence(scenario.imu_data, scenario.t_poses_s, world @ scenario.T_world_body)
        for world in (torch.eye(4, dtype=torch.float64), far)
    ]
    near, distant = calibrate_imu_to_mocap(sequences, scenario.imu.noise, batched=False)
    assert distant.solver.converged and distant.gyroscope_rms < 1.2 * scenario.imu.noise.gyroscope_sigma
    assert torch.allclose(distant.T_body_imu, near.T_body_imu, atol=1e-9, rtol=0)
    assert abs(distant.timeshift_poses_imu - near.timeshift_poses_imu) < 1e-10
