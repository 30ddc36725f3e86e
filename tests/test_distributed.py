"""Sharding over processes: shard's blocks, the one-process fallback, and two gloo processes under torchrun
giving the single-process answers in input order (every rank, empty shards and errors on one rank included)."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchspline import MocapSequence, TorchsplineError, calibrate_imu_to_mocap
from torchspline.distributed import all_reduce_mean_, calibrate_imu_to_mocap_distributed, shard
from torchspline.sim import mocap_scenario

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "distributed_mocap.py"
DURATION_S = 4.0
SEEDS = (1, 2, 3)  # the example's seeds for --sequences 3: 3 sequences on 2 ranks are shards of 2 and 1

# Run by torchrun in 2 processes; every rank saves what it got.
WORKER = """
import sys

import torch
import torch.distributed as dist

from torchspline import MocapSequence
from torchspline.distributed import all_reduce_mean_, calibrate_imu_to_mocap_distributed, shard
from torchspline.errors import InitialisationError, TorchsplineError
from torchspline.sim import mocap_scenario

out, duration_s, seeds = sys.argv[1], float(sys.argv[2]), [int(s) for s in sys.argv[3].split(",")]
dist.init_process_group("gloo")
rank = dist.get_rank()
scenarios = [mocap_scenario(duration_s=duration_s, seed=seed) for seed in seeds]
sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
noise = scenarios[0].imu.noise
everything = calibrate_imu_to_mocap_distributed(sequences, noise)
first_only = calibrate_imu_to_mocap_distributed(sequences[:1], noise)  # rank 1's shard is empty
# Reversed pose times: rank 1's shard fails at once while rank 0 solves; both must raise, neither hang.
backwards = MocapSequence(sequences[0].imu, sequences[0].t_poses_s.flip(0), sequences[0].T_world_body)
try:
    calibrate_imu_to_mocap_distributed([sequences[1], backwards], noise)
    error = None
except InitialisationError as caught:
    error = str(caught)
# No sequences on rank 1 (an empty list): every rank raises, none waits for it in the gather.
try:
    calibrate_imu_to_mocap_distributed(sequences[:1] if rank == 0 else [], noise)
    mismatch = None
except TorchsplineError as caught:
    mismatch = str(caught)
gradients = [torch.full((2, 3), float(rank)), (rank + 1.0) * torch.arange(6.0).reshape(3, 2).mT]  # the 2nd not contiguous
all_reduce_mean_(gradients)
saved = {"world_size": dist.get_world_size(), "shard": shard(sequences), "everything": everything, "first_only": first_only}
torch.save({**saved, "error": error, "mismatch": mismatch, "gradients": gradients}, f"{out}/rank{rank}.pt")
dist.barrier()  # as in the example: no rank tears the group down while another still uses it
dist.destroy_process_group()
"""


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def run(command: list[str], launch: bool) -> subprocess.CompletedProcess:
    """``command`` (a script and its arguments) in 2 gloo processes under torchrun, or plainly in one."""
    if launch:
        port = str(free_port())
        command = ["-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1", "--master_port", port, *command]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    result = subprocess.run([sys.executable, *command], capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert result.returncode == 0, f"exit {result.returncode}\n{result.stdout}\n{result.stderr}"
    return result


def assert_same(results, reference) -> None:
    assert len(results) == len(reference)
    for got, expected in zip(results, reference):
        assert torch.allclose(got.T_body_imu, expected.T_body_imu, rtol=0, atol=1e-8)
        assert abs(got.timeshift_poses_imu - expected.timeshift_poses_imu) < 1e-9
        assert torch.allclose(got.gyroscope_bias, expected.gyroscope_bias, rtol=0, atol=1e-8)
        assert torch.allclose(got.accelerometer_bias, expected.accelerometer_bias, rtol=0, atol=1e-8)
        assert got.solver.iterations == expected.solver.iterations
        assert got.T_body_imu.device.type == "cpu"


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread for the in-process solves: on 2 shared cores two threads spin against each
    other (3 sequences of 4 s: 16 s on one thread, over 100 s on two with a second process busy)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def scenarios():
    return [mocap_scenario(duration_s=DURATION_S, seed=seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def sequences(scenarios):
    return [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]


@pytest.fixture(scope="module")
def reference(scenarios, sequences):
    """One process, one batched solve: the answers the shards must reproduce."""
    results = calibrate_imu_to_mocap(sequences, scenarios[0].imu.noise)
    # Distinct answers per sequence, so results put in the wrong order fail assert_same.
    for i in range(len(results)):
        for j in range(i):
            assert (results[i].T_body_imu - results[j].T_body_imu).abs().max() > 1e-4
            assert abs(results[i].timeshift_poses_imu - results[j].timeshift_poses_imu) > 1e-6
    return results


@pytest.mark.parametrize("count", [0, 1, 2, 3, 7, 8, 10])
@pytest.mark.parametrize("world_size", [1, 2, 3, 4, 9])
def test_shard_gives_balanced_contiguous_blocks_covering_every_index_once(count, world_size):
    blocks = [shard(count, rank=rank, world_size=world_size) for rank in range(world_size)]
    assert [i for block in blocks for i in block] == list(range(count))  # contiguous, in rank order
    sizes = [len(block) for block in blocks]
    assert max(sizes) - min(sizes) <= 1
    assert sizes == sorted(sizes, reverse=True)  # the first ranks take the remainder


def test_shard_examples_and_defaults():
    assert shard(list("abcdefgh"), rank=0, world_size=2) == [0, 1, 2, 3]
    assert shard(list("abcdefgh"), rank=1, world_size=2) == [4, 5, 6, 7]
    assert shard(3, rank=1, world_size=2) == [2]
    assert shard(1, rank=1, world_size=2) == []
    assert shard(range(5)) == [0, 1, 2, 3, 4]  # no process group: rank 0 of 1
    assert shard(np.int64(3), rank=np.int32(1), world_size=np.int64(2)) == [2]  # numpy's integers as Python's


@pytest.mark.parametrize(
    ("items", "rank", "world_size", "message"),
    [
        (4, 0, 0, r"world_size must be an int >= 1, got 0"),
        (4, 0, 2.0, r"world_size must be an int >= 1, got 2.0"),
        (4, -1, 2, r"rank must be an int in \[0, 2\), got -1"),
        (4, 2, 2, r"rank must be an int in \[0, 2\), got 2"),
        (4, 1, None, r"rank must be an int in \[0, 1\), got 1"),
        (4, True, 2, r"rank must be an int in \[0, 2\), got True"),
        (-1, 0, 1, r"items must be a count >= 0, got -1"),
        (object(), 0, 1, r"items must be a sized collection or a count, got object"),
    ],
)
def test_shard_rejects_bad_arguments(items, rank, world_size, message):
    with pytest.raises(TorchsplineError, match=message):
        shard(items, rank=rank, world_size=world_size)


def test_all_reduce_mean_without_a_process_group_leaves_tensors_alone():
    gradients = [torch.tensor([1.0, -2.0]), torch.arange(6.0).reshape(3, 2).mT]
    expected = [g.clone() for g in gradients]
    assert all_reduce_mean_(gradients) is None
    assert all(torch.equal(g, e) for g, e in zip(gradients, expected))
    with pytest.raises(TorchsplineError, match="tensors must be torch.Tensors, got NoneType at position 1"):
        all_reduce_mean_([torch.zeros(1), None])
    with pytest.raises(TorchsplineError, match="tensors must be floating point to hold a mean, got torch.int64 at position 0"):
        all_reduce_mean_([torch.arange(3)])


MEAN_WORKER = """
import sys

import torch
import torch.distributed as dist

from torchspline.distributed import all_reduce_mean_

dist.init_process_group("gloo")
rank = dist.get_rank()
gradients = [torch.full((2, 3), float(rank)), (rank + 1.0) * torch.arange(6.0).reshape(3, 2).mT]  # the 2nd not contiguous
all_reduce_mean_(gradients)
torch.save(gradients, f"{sys.argv[1]}/mean{rank}.pt")
dist.barrier()
dist.destroy_process_group()
"""


def test_all_reduce_mean_of_two_gloo_processes_is_the_mean_of_their_values(tmp_path):
    # The slow test's collective alone, for the fast suite: the mean of rank 0's and rank 1's values
    # (0 and 1; 1x and 2x), kept in place, on both ranks; their sum had passed every fast test.
    worker = tmp_path / "mean.py"
    worker.write_text(MEAN_WORKER)
    run([str(worker), str(tmp_path)], launch=True)
    for rank in range(2):
        gradients = torch.load(tmp_path / f"mean{rank}.pt")
        assert torch.equal(gradients[0], torch.full((2, 3), 0.5))
        assert torch.equal(gradients[1], 1.5 * torch.arange(6.0).reshape(3, 2).mT)


def test_distributed_calibration_rejects_no_sequences(scenarios):
    with pytest.raises(ValueError, match="expected at least one mocap sequence, got none"):
        calibrate_imu_to_mocap_distributed([], scenarios[0].imu.noise)


@pytest.mark.slow
def test_without_a_process_group_it_gives_the_single_process_answers(scenarios, sequences, reference):
    assert_same(calibrate_imu_to_mocap_distributed(sequences[1:2], scenarios[0].imu.noise), reference[1:2])


@pytest.mark.slow
def test_two_gloo_processes_give_every_rank_the_single_process_answers_in_input_order(tmp_path, reference):
    worker = tmp_path / "worker.py"
    worker.write_text(WORKER)
    run([str(worker), str(tmp_path), str(DURATION_S), ",".join(map(str, SEEDS))], launch=True)
    ranks = [torch.load(tmp_path / f"rank{rank}.pt", weights_only=False) for rank in range(2)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert [r["shard"] for r in ranks] == [[0, 1], [2]]
    for saved in ranks:
        assert_same(saved["everything"], reference)
        assert_same(saved["first_only"], reference[:1])  # with rank 1's shard empty
        # Rank 1 failed on its shard (input sequence 1); both ranks raised its error, which numbers
        # the sequence as the input list does.
        assert saved["error"] is not None and "on rank 1" in saved["error"] and "input sequences [1]" in saved["error"]
        assert "sequence 1: pose timestamps must strictly increase" in saved["error"]
        assert saved["mismatch"] is not None and "list lengths [1, 0]" in saved["mismatch"]
        # The mean of rank 0's and rank 1's values (0 and 1; 1x and 2x), kept in place.
        assert torch.equal(saved["gradients"][0], torch.full((2, 3), 0.5))
        assert torch.equal(saved["gradients"][1], 1.5 * torch.arange(6.0).reshape(3, 2).mT)


@pytest.mark.slow
def test_example_under_torchrun_reports_every_sequence(tmp_path, reference):
    output = tmp_path / "results.pt"
    out = run([str(EXAMPLE), "--sequences", "2", "--duration", str(DURATION_S), "--output", str(output)], launch=True).stdout
    lines = re.findall(r"^sequence (\d+): rotation error ([0-9.]+) deg, timeshift error ([-+0-9.]+) ms, converged (\w+)$", out, re.M)
    assert [int(index) for index, *_ in lines] == [0, 1], out  # rank 0 prints once, in input order
    for _, rotation_deg, timeshift_ms, converged in lines:
        assert float(rotation_deg) < 0.1 and abs(float(timeshift_ms)) < 0.3 and converged == "True"
    assert re.search(r"^wall time [0-9.]+ s, 2 sequences, 2 processes, backend gloo$", out, re.M), out
    assert_same(torch.load(output, weights_only=False), reference[:2])


@pytest.mark.slow
def test_example_runs_as_one_plain_process(tmp_path, reference):
    output = tmp_path / "results.pt"
    out = run([str(EXAMPLE), "--sequences", "1", "--duration", str(DURATION_S), "--output", str(output)], launch=False).stdout
    assert re.search(r"^sequence 0: rotation error [0-9.]+ deg", out, re.M), out
    assert re.search(r"^wall time [0-9.]+ s, 1 sequences, 1 processes, backend gloo$", out, re.M), out
    assert_same(torch.load(output, weights_only=False), reference[:1])


def test_distributed_calibration_passes_sequence_numbers_on_for_its_shard(scenarios, sequences):
    # sequence_numbers, documented as passed on, collided with the shard's own numbers (a TypeError).
    import math

    from torchspline import ImuMeasurements

    imu = sequences[0].imu
    gyroscope = imu.gyroscope.clone()
    gyroscope[5, 0] = math.nan
    broken = MocapSequence(
        ImuMeasurements(imu.t_s, gyroscope, imu.accelerometer, imu.mask), sequences[0].t_poses_s, sequences[0].T_world_body
    )
    with pytest.raises(ValueError, match="sequence 7: IMU sample 5 is not finite"):
        calibrate_imu_to_mocap_distributed([broken], scenarios[0].imu.noise, sequence_numbers=[7])
    with pytest.raises(ValueError, match=r"one sequence number per sequence \(1\), got 2"):
        calibrate_imu_to_mocap_distributed([broken], scenarios[0].imu.noise, sequence_numbers=[7, 8])
