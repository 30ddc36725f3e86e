"""Many sequences across processes with :mod:`torch.distributed`: shard, calibrate, gather.

The convention: with ``W`` ranks and ``N`` items, rank ``r`` owns one contiguous block of indices, the
first ``N mod W`` ranks one item more than the others (8 items on 2 ranks: ``0..3`` and ``4..7``; 3 items:
``0, 1`` and ``2``; more ranks than items leaves the last ranks empty). Every rank calls with the full
list, touches only its own block, and every rank gets the full result list back in input order (gathered
with :func:`torch.distributed.all_gather_object`, on the CPU). Use the ``gloo`` backend for CPU
processes and ``nccl`` for one GPU per process (``torch.cuda.set_device(local_rank)`` before
``init_process_group``, as ``all_gather_object`` on nccl uses the current device). Launch with
``torchrun --nproc_per_node W script.py``: it sets ``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and
``MASTER_PORT``, which ``torch.distributed.init_process_group(backend)`` reads; end with
``dist.barrier()`` and then ``dist.destroy_process_group()`` on every rank, so that no rank tears down
its connections while another still uses them (``examples/distributed_mocap.py``). Without an initialised
process group everything here runs as one process and gives the same answers.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Sequence, Sized
from typing import Any

import torch
import torch.distributed as dist

from ._validation import check_count
from .errors import TorchsplineError
from .imu import ImuNoise
from .mocap import MocapCalibration, calibrate_imu_to_mocap
from .records import MocapSequence

__all__ = ["shard", "calibrate_imu_to_mocap_distributed", "all_reduce_mean_"]


def _initialised() -> bool:
    return dist.is_available() and dist.is_initialized()


def _is_int(value: object) -> bool:
    # numbers.Integral: numpy's integers too (numpy.int64(8) had been refused), as _validation.check_count.
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def shard(items: Sized | int, rank: int | None = None, world_size: int | None = None) -> list[int]:
    """The indices of ``items`` that ``rank`` owns: a contiguous block, balanced to within one item.

    Args:
        items: the items (anything with a length), or their number.
        rank: this process's rank; by default torch.distributed's when initialised, else 0.
        world_size: the number of processes; by default torch.distributed's when initialised, else 1.

    Returns:
        Increasing indices ``start, ..., stop - 1``; empty where there are more ranks than items.

    Raises:
        TorchsplineError: ``items`` is neither sized nor a count >= 0, ``world_size`` is not an int >= 1,
            or ``rank`` is not an int in ``[0, world_size)``.

    Example:
        >>> shard(range(8), rank=1, world_size=2)
        [4, 5, 6, 7]
        >>> [shard(3, rank=r, world_size=2) for r in range(2)]
        [[0, 1], [2]]
    """
    if _is_int(items):
        count = items
    elif isinstance(items, Sized):
        count = len(items)
    else:
        raise TorchsplineError(f"items must be a sized collection or a count, got {type(items).__name__}")
    if count < 0:
        raise TorchsplineError(f"items must be a count >= 0, got {count}")
    if world_size is None:
        world_size = dist.get_world_size() if _initialised() else 1
    if rank is None:
        rank = dist.get_rank() if _initialised() else 0
    world_size = check_count(world_size, "world_size", 1, TorchsplineError)
    if not _is_int(rank) or not 0 <= rank < world_size:
        raise TorchsplineError(f"rank must be an int in [0, {world_size}), got {rank!r}")
    base, extra = divmod(count, world_size)
    start = rank * base + min(rank, extra)
    return list(range(start, start + base + (rank < extra)))


def _to_cpu(value: Any) -> Any:
    """``value`` with every tensor in it (in dataclasses, lists, tuples, dicts) detached and on the CPU."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: _to_cpu(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init})
    if isinstance(value, (list, tuple)):
        return type(value)(_to_cpu(v) for v in value)
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    return value


def _on_rank(failure: Exception, message: str) -> Exception:
    """An error of ``failure``'s type (so ``except InitialisationError`` still works) with ``message``."""
    try:
        error = type(failure)(message)
    except Exception:  # a constructor that takes other arguments
        error = RuntimeError(message)
    error.__cause__ = failure
    return error


def calibrate_imu_to_mocap_distributed(sequences: Sequence[MocapSequence], noise: ImuNoise, **kwargs: Any) -> list[MocapCalibration]:
    """:func:`~torchspline.calibrate_imu_to_mocap` with the sequences sharded over the process group.

    Every rank passes the same full list; each calibrates only the sequences of its :func:`shard` in one
    batched solve (the others are never read, so a rank may pass placeholders for them), and all ranks
    return all results. Batched and one-by-one solves agree, so the answers equal one process's.

    Args:
        sequences: all recordings, the same list on every rank.
        noise: the IMUs' noise densities, shared by all sequences.
        **kwargs: passed on to :func:`~torchspline.calibrate_imu_to_mocap` (``batched`` defaults to True;
            ``sequence_numbers``, as there, numbers the whole list, and each rank passes its shard's).

    Returns:
        One :class:`~torchspline.MocapCalibration` per sequence, in input order, tensors on the CPU.

    Raises:
        ValueError: no sequences, or what :func:`~torchspline.calibrate_imu_to_mocap` raised on any rank:
            the same type on every rank (so none waits for the others), its message naming the rank.
        TorchsplineError: the ranks were given lists of different lengths.
    """
    kwargs.setdefault("batched", True)
    numbers = kwargs.pop("sequence_numbers", None)  # the whole list's, as one process's; each shard gets its own
    indices = shard(sequences) if sequences else []
    error: Exception | None = None
    local: list[MocapCalibration] = []
    try:
        if not sequences:  # raised after the gather below, so that no other rank waits in it
            raise TorchsplineError("expected at least one mocap sequence, got none")
        numbers = list(range(len(sequences))) if numbers is None else list(numbers)
        if len(numbers) != len(sequences):
            raise TorchsplineError(f"expected one sequence number per sequence ({len(sequences)}), got {len(numbers)}")
        if indices:
            shard_numbers = [numbers[i] for i in indices]
            calibrations = calibrate_imu_to_mocap([sequences[i] for i in indices], noise, sequence_numbers=shard_numbers, **kwargs)
            local = [_to_cpu(r) for r in calibrations]
    except Exception as caught:  # gathered below and raised on every rank, so no rank blocks in the gather
        if not _initialised():
            raise
        error = caught
    if not _initialised():
        return local
    gathered: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, (len(sequences), indices, local, error))
    lengths = [g[0] for g in gathered]
    if len(set(lengths)) > 1:
        raise TorchsplineError(f"expected the same sequences on every rank, got list lengths {lengths} on ranks 0..{len(lengths) - 1}")
    for rank, (_, owned, _, failure) in enumerate(gathered):
        if failure is not None:
            raise _on_rank(failure, f"on rank {rank}, whose shard is input sequences {owned}: {failure}")
    results: list[MocapCalibration | None] = [None] * len(sequences)
    for _, owned, calibrations, _ in gathered:
        for index, calibration in zip(owned, calibrations, strict=True):
            results[index] = calibration
    return results  # type: ignore[return-value]  # shard() covers every index exactly once


def all_reduce_mean_(tensors: Sequence[torch.Tensor]) -> None:
    """Average ``tensors`` over the ranks, in place; a no-op without an initialised process group.

    For data-parallel tuning over sequence shards: call it on the gradients after ``backward`` and
    before the optimiser step, on every rank with the same tensors in the same order. The mean is over
    ranks: for the mean over all ``N`` sequences with unequal shards, take as each rank's loss the sum
    over its shard times ``world_size / N`` (a rank with an empty shard passes zeros, not None).

    Args:
        tensors: the tensors, any shapes, each the same on every rank.

    Raises:
        TorchsplineError: an entry is not a floating-point (or complex) tensor.

    Example:
        >>> gradients = [torch.ones(2), torch.zeros(3)]
        >>> all_reduce_mean_(gradients)
        >>> gradients[0]
        tensor([1., 1.])
    """
    for position, tensor in enumerate(tensors):
        if not isinstance(tensor, torch.Tensor):
            raise TorchsplineError(f"tensors must be torch.Tensors, got {type(tensor).__name__} at position {position}")
        if not (tensor.is_floating_point() or tensor.is_complex()):
            # A mean does not fit an integer tensor in place (gloo's division had failed mid-way).
            raise TorchsplineError(f"tensors must be floating point to hold a mean, got {tensor.dtype} at position {position}")
    if not _initialised():
        return
    world_size = dist.get_world_size()
    for tensor in tensors:
        # gloo has no ReduceOp.AVG; collectives need contiguous memory.
        buffer = tensor.detach() if tensor.is_contiguous() else tensor.detach().contiguous()
        dist.all_reduce(buffer, op=dist.ReduceOp.SUM)
        tensor.detach().copy_(buffer.div_(world_size))
