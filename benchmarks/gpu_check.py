"""The one prepared device check: CUDA gives the CPU's answers, and how fast it is.

Run it when a GPU is lent (the ``device`` tool: ``python benchmarks/gpu_check.py --out $OUT``, a few
minutes), and as a dry run anywhere with ``--device cpu --quick``. Four parts, each compared with the
CPU before it is timed:

1. Spline evaluation: an SE(3) spline through 1000 control poses at 1M random times with two
   derivatives, float32 and float64, eager and compiled; the largest difference from the CPU's values
   and ns per query (CUDA synchronised around each timed call, best of 5 after a warm-up).
2. Batched IMU-to-mocap fits (``calibrate_imu_to_mocap``, 10 s simulated sequences): the answers for
   B = 2 against the CPU's, then sequences per second against B, batched and (for the smaller B)
   sequential.
3. A gradient through the fit (implicit function theorem, ``levenberg_marquardt(differentiable=True)``)
   on a 2 s problem: the CUDA gradient against the CPU's.
4. One linearisation of a camera-IMU calibration's target term (``benchmarks/linearisation.py`` (f):
   400 frames x 120 corners, Huber, radtan; global and rolling shutter) in closed form: the normal
   equations against the CPU's, and ms per linearisation in closed form and by forward mode.

Prints markdown tables and writes ``gpu_check.json`` into ``--out`` (default: the current folder).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path

import torch
from common import cpu_name

import torchspline as ts
from torchspline import MocapSequence, calibrate_imu_to_mocap
from torchspline.lie import exp_se3
from torchspline.sim import mocap_scenario


def synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_of(fn, device: torch.device, repeats: int = 5) -> float:
    fn()
    synchronise(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronise(device)
        times.append(time.perf_counter() - start)
    return min(times)


def random_poses(k: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    steps = exp_se3(0.2 * torch.randn(k, 6, generator=gen, dtype=torch.float64))
    poses = [torch.eye(4, dtype=torch.float64)]
    for step in steps[1:]:
        poses.append(poses[-1] @ step)
    return torch.stack(poses)


def spline_evaluation(device: torch.device, queries: int) -> list[dict]:
    rows = []
    poses = random_poses(1000)
    gen = torch.Generator().manual_seed(1)
    for dtype in (torch.float32, torch.float64):
        cpu = ts.SE3Spline.from_poses(poses.to(dtype), dt=0.1)
        start, end = cpu.time_range
        t = start + (end - start) * torch.rand(queries, generator=gen, dtype=torch.float64)
        with torch.no_grad():
            reference = cpu.evaluate(t, derivatives=2)
            spline = copy.deepcopy(cpu).to(device)
            t_device = t.to(device)
            for compiled in (False, True):
                with ts.compiled_kernels(enabled=compiled):
                    out = spline.evaluate(t_device, derivatives=2)
                    difference = max(float((a.cpu() - b).abs().max()) for a, b in zip(out, reference))
                    seconds = best_of(lambda: spline.evaluate(t_device, derivatives=2), device)
                rows.append(
                    dict(
                        dtype=str(dtype).removeprefix("torch."),
                        compiled=compiled,
                        max_difference_from_cpu=difference,
                        ns_per_query=seconds / queries * 1e9,
                    )
                )
    print("| dtype | kernels | max difference from CPU | ns per query |")
    print("|---|---|---:|---:|")
    for r in rows:
        kernels = "compiled" if r["compiled"] else "eager"
        print(f"| {r['dtype']} | {kernels} | {r['max_difference_from_cpu']:.1e} | {r['ns_per_query']:.1f} |")
    return rows


def batched_fits(device: torch.device, sizes: list[int], sequential_up_to: int) -> dict:
    scenarios = [mocap_scenario(duration_s=10.0, seed=seed) for seed in range(max(sizes))]
    noise = scenarios[0].imu.noise
    sequences = [MocapSequence(s.imu_data, s.t_poses_s, s.T_world_body) for s in scenarios]
    on_device = [s.to(device) for s in sequences]
    cpu = calibrate_imu_to_mocap(sequences[:2], noise)
    dev = calibrate_imu_to_mocap(on_device[:2], noise)
    agreement = dict(
        T_body_imu=max(float((a.T_body_imu - b.T_body_imu.cpu()).abs().max()) for a, b in zip(cpu, dev)),
        timeshift_s=max(abs(a.timeshift_poses_imu - b.timeshift_poses_imu) for a, b in zip(cpu, dev)),
    )
    print(f"B = 2, device against CPU: max |ΔT_body_imu| {agreement['T_body_imu']:.1e}, max |Δtimeshift| {agreement['timeshift_s']:.1e} s")
    rows = []
    for b in sizes:
        synchronise(device)
        start = time.perf_counter()
        calibrate_imu_to_mocap(on_device[:b], noise, batched=True)
        synchronise(device)
        batched = time.perf_counter() - start
        sequential = math.nan
        if b <= sequential_up_to:
            start = time.perf_counter()
            calibrate_imu_to_mocap(on_device[:b], noise, batched=False)
            synchronise(device)
            sequential = time.perf_counter() - start
        rows.append(dict(B=b, batched_s=batched, sequential_s=sequential, sequences_per_s=b / batched))
    print("| B | batched (s) | sequential (s) | speed-up | sequences/s |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        speed_up = r["sequential_s"] / r["batched_s"]
        print(f"| {r['B']} | {r['batched_s']:.1f} | {r['sequential_s']:.1f} | {speed_up:.2f}x | {r['sequences_per_s']:.2f} |")
    return dict(agreement=agreement, rows=rows)


def implicit_gradient(device: torch.device) -> dict:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from implicit_gradient import loss, problem

    from torchspline.solvers import levenberg_marquardt

    gradients = []
    for where in (torch.device("cpu"), device):
        make, terms, _, _ = problem(2.0, where)
        objective = make()
        phi = torch.zeros(4, dtype=torch.float64, device=where, requires_grad=True)
        result = levenberg_marquardt(objective, objective.trajectory, terms(phi), max_iterations=40, tolerance=1e-12, differentiable=True)
        (gradient,) = torch.autograd.grad(loss(objective, result.parameters), phi)
        gradients.append(gradient.cpu())
    relative = float((gradients[0] - gradients[1]).norm() / gradients[0].norm())
    print(f"implicit gradient, device against CPU: relative difference {relative:.1e}")
    return dict(relative_difference=relative)


def camera_terms(device: torch.device, frames: int) -> list[dict]:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from linearisation import reweighted_forward_term, target_problem

    from torchspline.residuals import target_term
    from torchspline.solvers._system import _global_parameters, _linearise

    rows = []
    print("| target term | shutter | max relative difference from the CPU | closed form (ms) | forward mode (ms) |")
    print("|---|---|---:|---:|---:|")
    for rolling in (False, True):
        systems, timed = [], {}
        for where in (torch.device("cpu"), device):
            objective, spline, data = target_problem(rolling, where, frames=frames)
            globals_ = _global_parameters(objective, spline)
            closed, forward = target_term(data), reweighted_forward_term(data)
            with torch.no_grad():
                found = _linearise(objective, spline, [closed], globals_)
                systems.append([x.cpu() for x in (found[0].band, *found[1:5])])
                if where == device:
                    for name, term in (("closed", closed), ("forward", forward)):
                        timed[name] = best_of(lambda term=term: _linearise(objective, spline, [term], globals_), device)
        difference = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(systems[1], systems[0]) if b.numel())
        shutter = "rolling" if rolling else "global"
        print(f"| {frames} x 120 corners | {shutter} | {difference:.1e} | {1e3 * timed['closed']:.1f} | {1e3 * timed['forward']:.1f} |")
        rows.append(dict(shutter=shutter, relative_difference=difference, closed_s=timed["closed"], forward_s=timed["forward"]))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="small sizes (a dry run)")
    parser.add_argument("--out", default=".", help="folder for gpu_check.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    print(f"device: {name}; torch {torch.__version__}")
    report = dict(device=name, torch=torch.__version__)
    report["spline_evaluation"] = spline_evaluation(device, 10_000 if args.quick else 1_000_000)
    report["implicit_gradient"] = implicit_gradient(device)
    report["camera_terms"] = camera_terms(device, 40 if args.quick else 400)
    report["batched_fits"] = batched_fits(device, [1, 2] if args.quick else [1, 2, 8, 32], 2 if args.quick else 8)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "gpu_check.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
