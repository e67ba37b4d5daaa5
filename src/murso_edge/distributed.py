"""The process group of a torchrun run: joining it, who this rank is, which samples it trains on, and a proof
that the ranks ended with the same weights.

Apart from the training engine because the pipeline needs it too (follower ranks of a recipe run join the group
before any stage trains), and neither should import the other for it. Outside torchrun every function is the
single-process case: rank 0 of 1.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

import torch


def world() -> tuple[int, int]:
    """(rank, world size) of a torchrun / DistributedDataParallel run, (0, 1) otherwise."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def join_process_group(cuda: bool = False) -> tuple[int, int]:
    """Join the process group torchrun describes (``WORLD_SIZE`` > 1): nccl when ``cuda`` (one GPU per rank,
    ``LOCAL_RANK``), gloo otherwise. Returns (rank, world size); (0, 1) outside torchrun."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        if cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if cuda else "gloo")
    return dist.get_rank(), dist.get_world_size()


def ranks_weight_sha256(model: torch.nn.Module) -> dict[str, Any] | None:
    """Every rank's sha256 of its trainable weights, gathered on all ranks (a collective: every rank must call
    it): DistributedDataParallel keeps them identical, and the record shows that it did. None outside torchrun."""
    import torch.distributed as dist

    rank, size = world()
    if size <= 1:
        return None
    h = hashlib.sha256()
    for v in model.parameters():
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    sums: list[Any] = [None] * size
    dist.all_gather_object(sums, h.hexdigest())
    return {"world_size": size, "backend": dist.get_backend(), "rank_weight_sha256": sums}


def rank_shard(start: int, n_steps: int, batch_size: int, rank: int, size: int) -> list[int]:
    """Sample indices of this rank: step k's global batch is images [start + k*B*W, start + (k+1)*B*W), and rank r
    renders its r-th slice of B. The union over ranks is the single-process stream of a W-times larger batch."""
    out: list[int] = []
    for k in range(n_steps):
        base = start + k * batch_size * size + rank * batch_size
        out.extend(range(base, base + batch_size))
    return out
