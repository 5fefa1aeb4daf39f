"""Evaluation samplers under DDP: every sample of a val/test split on exactly one rank.

Lightning's default ``DistributedSampler`` pads each rank's share to the same length by
repeating the first samples, so a split of 31 images on 2 ranks is scored as 32: mIoU and
mAP would count one image twice. The datamodules' val/test loaders use this unpadded sampler
instead (Lightning keeps a ``DistributedSampler`` it finds in a loader), so the metrics the
ranks reduce together equal a single-process run's. Ranks may then run one batch apart,
which is safe in evaluation: nothing is synchronised per batch there.
"""

from __future__ import annotations

from collections.abc import Sized

import torch
from torch.utils.data import Sampler
from vloc_runtime.subcommands import CommandError


def evaluation_sampler(dataset: Sized, split: str) -> Sampler | None:
    """The unpadded distributed sampler for ``dataset`` under DDP; None in a single process."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return None
    world_size = torch.distributed.get_world_size()
    if world_size == 1:
        return None
    if len(dataset) < world_size:
        # A rank with nothing to evaluate would never join the end-of-epoch reductions (a hang).
        raise CommandError(f"the {split} split has {len(dataset)} sample(s), fewer than the {world_size} DDP processes; "
                           f"use fewer devices for it")
    from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler

    return UnrepeatedDistributedSampler(dataset, num_replicas=world_size, rank=torch.distributed.get_rank(), shuffle=False)
