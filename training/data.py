"""Batches for the detector's training: collation, the in-memory frame cache, the
loaders, and the seeding that makes every epoch's random draws a function of
(seed, epoch), so that ``--resume`` continues exactly."""

from __future__ import annotations

import random
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml
from torch.utils.data import DataLoader, DistributedSampler

from uavguide.datasets.loader import pack_planes

from .config import TrainConfig
from .device import DistInfo


def collate(batch):
    """[(image (C, H, W), target)] -> (images (B, C, H, W), [target])."""
    return torch.stack([b[0] for b in batch]), [b[1] for b in batch]


def worker_init(_worker_id: int) -> None:
    # a worker process has one core's worth of work: no OpenCV thread pool per worker
    cv2.setNumThreads(1)


class _PlaneReader(torch.utils.data.Dataset):
    """Index -> (index, packed ``dataset.load_planes(index)``), to fill the cache in workers."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        return i, pack_planes(self.dataset.load_planes(i))  # the loader's float16 packing


def _identity(x):
    return x


def cache_planes(dataset, num_workers: int) -> bool:
    """Decode every frame once (in ``num_workers`` workers) and serve the dataset's
    ``load_planes`` from memory (``DetectionDataset.use_plane_cache``); returns False
    (and changes nothing) for datasets without that method."""
    if not hasattr(dataset, "use_plane_cache"):
        return False
    dataset.use_plane_cache(None)  # decode from the files while filling
    loader = DataLoader(
        _PlaneReader(dataset),
        batch_size=None,
        num_workers=num_workers,
        collate_fn=_identity,
        worker_init_fn=worker_init,
    )
    dataset.use_plane_cache(dict(loader))
    return True


def make_loader(
    dataset, batch, shuffle, cfg: TrainConfig, info: DistInfo, collate_fn, pin_memory=False
) -> DataLoader:
    """The training loader: this process's share of ``dataset`` (DistributedSampler),
    ``cfg.num_workers`` workers; ``pin_memory`` (on CUDA) lets batches copy to the GPU
    asynchronously while the next one is prepared."""
    sampler = DistributedSampler(
        dataset,
        num_replicas=info.world_size,
        rank=info.rank,
        shuffle=shuffle,
        seed=cfg.seed,
        drop_last=False,
    )
    return DataLoader(
        dataset,
        batch_size=batch,
        sampler=sampler,
        num_workers=cfg.num_workers,
        collate_fn=collate_fn,
        drop_last=shuffle and len(sampler) >= batch,  # no 1-image batches for BN
        worker_init_fn=worker_init,
        generator=torch.Generator(),
        persistent_workers=False,  # fresh workers see set_epoch's epoch
        pin_memory=pin_memory,
    )


def make_val_loader(
    val_set, batch: int, cfg: TrainConfig, collate_fn, pin_memory=False
) -> DataLoader:
    """The validation loader: every image once, in order."""
    return DataLoader(
        val_set,
        batch_size=batch,
        shuffle=False,
        num_workers=cfg.num_workers,
        collate_fn=collate_fn,
        worker_init_fn=worker_init,
        pin_memory=pin_memory,
    )


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def seed_epoch(loader: DataLoader, dataset, seed: int, epoch: int) -> None:
    """Make every random draw of ``epoch`` a function of (seed, epoch) (exact resume):
    the global generators, the sampler's order, the workers' base seeds, the dataset's
    augmentation."""
    es = epoch_seed(seed, epoch)
    seed_everything(es)
    loader.sampler.set_epoch(epoch)
    loader.generator.manual_seed(es)  # worker base seeds
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)


def load_data_config(root: Path) -> dict:
    """The dataset's ``dataset.yaml`` (how it was rendered) as a dict, {} without one;
    the checkpoint records it (the camera's field of view travels to the runtime)."""
    path = root / "dataset.yaml"
    if not path.is_file():
        return {}
    data = yaml.safe_load(path.read_text())
    return data if isinstance(data, dict) else {}
