"""Training on several processes with PyTorch's own engine: ``torchrun`` sets the ranks, DistributedDataParallel
averages the gradients (NCCL on GPUs, gloo on the CPU), and the batches are a function of the step alone.

Every rank draws the same epoch permutation of the images (``DistributedSampler``'s, seeded by the epoch) and takes
its interleaved shard of it; the global batch of step ``t`` is the same set of images for any number of ranks, and
each image's warp comes from a generator keyed by (seed, step, slot in the global batch). So a run gives the same
global batches on 1 or N ranks and resumes on another number of ranks from nothing but the step.
"""

import os
from dataclasses import dataclass
from typing import List

import numpy as np

from ...core.errors import ConfigError


@dataclass(frozen=True)
class Ranks:
    """This process's place in the run: ``world`` processes, this one ``rank`` (0 writes checkpoints and reports)."""

    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def ranks_from_env() -> Ranks:
    """The ranks torchrun set (WORLD_SIZE, RANK, LOCAL_RANK), or a single process."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError as exc:
        raise ConfigError(f"WORLD_SIZE/RANK/LOCAL_RANK must be integers ({exc}); start the run with torchrun") from exc
    if world < 1 or not 0 <= rank < world:
        raise ConfigError(f"rank {rank} of world size {world} is not a valid place; start the run with torchrun")
    return Ranks(world, rank, local)


def init(ranks: Ranks, device: str) -> str:
    """Join the process group (NCCL for CUDA, gloo for the CPU) if there is more than one rank; the device to use."""
    if not ranks.distributed:
        return device
    import torch
    import torch.distributed as dist

    if device == "cuda":
        torch.cuda.set_device(ranks.local_rank)
        device = f"cuda:{ranks.local_rank}"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return device


def barrier(ranks: Ranks) -> None:
    if ranks.distributed:
        import torch.distributed as dist

        dist.barrier()


def shard(count: int, batch: int, step: int, seed: int, ranks: Ranks) -> List[int]:
    """This rank's image indices at ``step``: its slice of the global batch ``batch`` from the epoch's permutation.

    ``batch`` must divide among the ranks; an epoch is ``count // batch`` steps (the tail of the permutation is
    dropped, as DistributedSampler's drop_last); with fewer images than the batch, images repeat.
    """
    from torch.utils.data import DistributedSampler

    if batch % ranks.world:
        raise ConfigError(f"the batch of {batch} image pairs does not divide among {ranks.world} ranks")
    local = batch // ranks.world
    pool = list(range(count)) * max(1, -(-batch // count))
    per_epoch = len(pool) // batch
    epoch, within = divmod(step, per_epoch)
    sampler = DistributedSampler(pool, num_replicas=ranks.world, rank=ranks.rank, shuffle=True, seed=seed)
    sampler.set_epoch(epoch)
    mine = list(sampler)[within * local : (within + 1) * local]
    return [pool[i] for i in mine]


def slots(batch: int, ranks: Ranks) -> List[int]:
    """The positions of this rank's images in the global batch (DistributedSampler interleaves the ranks)."""
    return list(range(ranks.rank, batch, ranks.world))


def warp_rng(seed: int, step: int, slot: int) -> np.random.Generator:
    """The generator of one image's warp: the same for that image on any number of ranks."""
    return np.random.default_rng([seed, step, slot])


def mean_over_ranks(values, ranks: Ranks):
    """The mean of a float tensor over the ranks (the global batch's loss, as the gradients are averaged)."""
    if not ranks.distributed:
        return values
    import torch.distributed as dist

    total = values.detach().clone()
    dist.all_reduce(total)
    return total / ranks.world


def check_in_sync(model, ranks: Ranks) -> None:
    """Raise if any rank's fix points (or shift limits) differ from the others' after a step."""
    if not ranks.distributed:
        return
    import torch
    import torch.distributed as dist

    device = next(model.parameters()).device  # NCCL reduces CUDA tensors only
    fix = torch.tensor([float(v) for v in model.fix_points().values()], dtype=torch.float64, device=device)
    low, high = fix.clone(), fix.clone()
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    if not torch.equal(low, high):
        names = [n for n, a, b in zip(model.fix_points(), low, high) if a != b]
        raise RuntimeError(f"the fix points of {names[:4]} differ between the ranks; the run is not in step")


def finish(ranks: Ranks) -> None:
    if ranks.distributed:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
