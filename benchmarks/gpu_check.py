"""The one prepared device check: CUDA gives the CPU's answers, and how fast it is.

Run it when a GPU is lent: first, here, ``bash benchmarks/gpu_wheels.sh`` (kornia, kornia_rs and
pytorch-kinematics as wheels into ``.whl``, which the device image lacks), then the ``device`` tool's
``run`` with ``carry: [".whl"]``, ``timeout_s: 540`` and the command ``bash benchmarks/gpu_run.sh``
(it installs the wheels, puts the checkout on ``PYTHONPATH`` and runs this script with ``--out $OUT``;
a few minutes). A dry run anywhere: ``python benchmarks/gpu_check.py --device cpu --quick --out DIR``.

Five parts, each compared with the CPU before it is timed, each with a verdict against a tolerance
(``TOLERANCES``), each run on its own (a failure is recorded with its traceback and the next part
runs) and written to ``gpu_check.json`` as soon as it ends; ``--parts`` picks some, and a part that
would start after ``--budget-s`` seconds is skipped:

1. ``spline``: an SE(3) spline through 1000 control poses at 1M random times with two derivatives,
   float32 and float64, eager; the largest difference from the CPU's values relative to their
   largest magnitude, and ns per query (CUDA synchronised around each timed call, best of 5 after a
   warm-up).
2. ``gradient``: a gradient through the fit (implicit function theorem,
   ``levenberg_marquardt(differentiable=True)``) on a 2 s problem, CUDA against CPU.
3. ``camera``: one linearisation of a camera-IMU calibration's target term (``benchmarks/linearisation.py``
   (f): 400 frames x 120 corners, Huber, radtan; global and rolling shutter) in closed form: the normal
   equations against the CPU's, and ms per linearisation in closed form and by forward mode.
4. ``fits``: batched IMU-to-mocap fits (``calibrate_imu_to_mocap``, 10 s simulated sequences): the
   answers for B = 2 against the CPU's (and converged), then sequences per second against B, batched
   and (for the smaller B) sequential, one run each, the initialisation included.
5. ``compiled``: the spline of 1. through ``compiled_kernels()`` (inductor; compiling takes tens of
   seconds to minutes per dtype, hence last).

Prints markdown tables and a verdict line, writes ``gpu_check.json`` into ``--out`` (default: the current
folder); exits 1 where a part failed or missed its tolerance.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
import traceback
from pathlib import Path

import torch
from common import cpu_name

import torchspline as ts
from torchspline import MocapSequence, calibrate_imu_to_mocap
from torchspline.lie import exp_se3
from torchspline.sim import mocap_scenario

# Largest admitted differences from the CPU: relative to the largest magnitude for values and normal
# equations, absolute for the fits' answers (whose iterations may round differently on the way).
TOLERANCES = {
    "spline_float32": 1e-4,
    "spline_float64": 1e-9,
    "gradient": 1e-6,
    "camera": 1e-9,
    "T_body_imu": 1e-6,
    "timeshift_s": 1e-7,
}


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


def spline_evaluation(device: torch.device, queries: int, compiled: bool) -> dict:
    """Part 1 (eager) or 5 (``compiled``)."""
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
            with ts.compiled_kernels(enabled=compiled):
                out = spline.evaluate(t_device, derivatives=2)
                difference = max(float((a.cpu() - b).abs().max() / b.abs().max().clamp_min(1e-30)) for a, b in zip(out, reference))
                seconds = best_of(lambda: spline.evaluate(t_device, derivatives=2), device)
        name = str(dtype).removeprefix("torch.")
        rows.append(
            dict(
                dtype=name,
                compiled=compiled,
                relative_difference_from_cpu=difference,
                ok=difference <= TOLERANCES[f"spline_{name}"],
                ns_per_query=seconds / queries * 1e9,
            )
        )
    print("| dtype | kernels | max relative difference from CPU | ns per query |")
    print("|---|---|---:|---:|")
    for r in rows:
        kernels = "compiled" if r["compiled"] else "eager"
        print(f"| {r['dtype']} | {kernels} | {r['relative_difference_from_cpu']:.1e} | {r['ns_per_query']:.1f} |", flush=True)
    return dict(rows=rows, ok=all(r["ok"] for r in rows))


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
        converged=all(b.solver.converged for b in dev),
        reasons=[b.solver.reason for b in dev],
    )
    ok = agreement["converged"] and all(agreement[name] <= TOLERANCES[name] for name in ("T_body_imu", "timeshift_s"))
    print(
        f"B = 2, device against CPU: max |ΔT_body_imu| {agreement['T_body_imu']:.1e}, max |Δtimeshift| "
        f"{agreement['timeshift_s']:.1e} s, converged {agreement['converged']} ({agreement['reasons']})",
        flush=True,
    )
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
        print(f"| {r['B']} | {r['batched_s']:.1f} | {r['sequential_s']:.1f} | {speed_up:.2f}x | {r['sequences_per_s']:.2f} |", flush=True)
    return dict(agreement=agreement, rows=rows, ok=ok)


def implicit_gradient(device: torch.device) -> dict:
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
    print(f"implicit gradient, device against CPU: relative difference {relative:.1e}", flush=True)
    return dict(relative_difference=relative, ok=relative <= TOLERANCES["gradient"])


def camera_terms(device: torch.device, frames: int) -> dict:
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
        print(
            f"| {frames} x 120 corners | {shutter} | {difference:.1e} | {1e3 * timed['closed']:.1f} | {1e3 * timed['forward']:.1f} |",
            flush=True,
        )
        rows.append(dict(shutter=shutter, relative_difference=difference, closed_s=timed["closed"], forward_s=timed["forward"]))
    return dict(rows=rows, ok=all(r["relative_difference"] <= TOLERANCES["camera"] for r in rows))


PARTS = ("spline", "gradient", "camera", "fits", "compiled")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="small sizes (a dry run)")
    parser.add_argument("--out", default=".", help="folder for gpu_check.json")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, of {', '.join(PARTS)} (default all)")
    parser.add_argument("--budget-s", type=float, default=420.0, help="start no part after this many seconds (default 420)")
    args = parser.parse_args()
    parts = [p for p in args.parts.split(",") if p]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        parser.error(f"unknown parts {unknown}; expected some of {list(PARTS)}")
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    print(f"device: {name}; torch {torch.__version__}", flush=True)
    report: dict = dict(device=name, torch=torch.__version__, tolerances=TOLERANCES, parts={})
    runs = {
        "spline": lambda: spline_evaluation(device, 10_000 if args.quick else 1_000_000, compiled=False),
        "gradient": lambda: implicit_gradient(device),
        "camera": lambda: camera_terms(device, 40 if args.quick else 400),
        "fits": lambda: batched_fits(device, [1, 2] if args.quick else [1, 2, 8, 32], 2 if args.quick else 8),
        "compiled": lambda: spline_evaluation(device, 10_000 if args.quick else 1_000_000, compiled=True),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    for part in parts:
        elapsed = time.perf_counter() - start
        if elapsed > args.budget_s:
            report["parts"][part] = dict(ok=False, skipped=f"not started: {elapsed:.0f} s past, budget {args.budget_s:g} s")
        else:
            print(f"\n## {part} ({elapsed:.0f} s in)", flush=True)
            began = time.perf_counter()
            try:
                report["parts"][part] = runs[part]()
            except Exception:  # recorded, and the next part runs
                report["parts"][part] = dict(ok=False, error=traceback.format_exc())
                print(report["parts"][part]["error"], flush=True)
            report["parts"][part]["seconds"] = time.perf_counter() - began
        (out / "gpu_check.json").write_text(json.dumps(report, indent=2))  # after every part
    failed = [part for part, found in report["parts"].items() if not found.get("ok")]
    print(f"\nverdict: {'FAIL: ' + ', '.join(failed) if failed else 'all parts within tolerance'} ({time.perf_counter() - start:.0f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
