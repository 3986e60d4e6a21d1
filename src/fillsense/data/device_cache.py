"""The sample cache held on the training device (``data.device_cache``): the cached arrays
(uint8 images, float vectors) are copied there once, and each batch is indexed and normalised
there, so a small net's step never waits on a host loader. The batches are those of the host
loader (same rows in the same order, the same normalisation), on another device."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import BatchSampler

from fillsense.data.normalise import normalise
from fillsense.ingest import DataConfigError

log = logging.getLogger(__name__)

# Copied to the device this many bytes at a time: a whole 1 GB cache never sits in host memory.
CHUNK_BYTES = 64 * 2**20


def training_device(accelerator: str) -> torch.device | None:
    """The device a trainer with this ``accelerator`` trains on (one device: the current CUDA
    device); None where that accelerator is not on this machine."""
    a = str(accelerator).lower()
    cuda = torch.cuda.is_available()
    if a in ("gpu", "cuda") or (a == "auto" and cuda):
        return torch.device("cuda", torch.cuda.current_device()) if cuda else None
    if a == "mps":
        return torch.device("mps") if torch.backends.mps.is_available() else None
    return torch.device("cpu") if a in ("cpu", "auto") else None


def choose_device(
    mode: str, accelerator: str, nbytes: int, max_fraction: float
) -> torch.device | None:
    """Where the cache goes; None: it stays on the host (the DataLoader's path). ``auto``: a
    CUDA device whose free memory holds the cache within ``max_fraction`` of it; ``on``: the
    trainer's device, whichever it is (the CPU too: the path the tests take)."""
    if mode == "off":
        return None
    device = training_device(accelerator)
    if mode == "on" and device is None:
        raise DataConfigError(
            f"data.device_cache=on: the trainer's accelerator {accelerator!r} is not available "
            "on this machine; use data.device_cache=auto or off"
        )
    if device is None or device.type != "cuda":
        return device if mode == "on" else None
    free, _ = torch.cuda.mem_get_info(device)
    if mode == "on" and nbytes > free:
        raise DataConfigError(
            f"data.device_cache=on: the cache needs {nbytes / 2**30:.2f} GiB, {device} has "
            f"{free / 2**30:.2f} GiB free; use data.device_cache=auto (host loader when it does "
            "not fit) or off"
        )
    if mode == "auto" and nbytes > max_fraction * free:
        log.info(
            "data.device_cache=auto: the cache (%.2f GiB) exceeds %.0f %% of %s's free memory "
            "(%.2f GiB): batches come from the host loader",
            nbytes / 2**30,
            100 * max_fraction,
            device,
            free / 2**30,
        )
        return None
    return device


def _to_device(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """A (memory-mapped) array copied to ``device`` a chunk of rows at a time."""
    dtype = torch.from_numpy(np.empty(0, array.dtype)).dtype
    out = torch.empty(array.shape, dtype=dtype, device=device)
    step = max(1, CHUNK_BYTES // max(1, array[:1].nbytes))
    for start in range(0, len(array), step):
        out[start : start + step].copy_(torch.from_numpy(np.array(array[start : start + step])))
    return out


class DeviceCache:
    """The arrays, labels and normalisation statistics of a cache on ``device``."""

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        labels: np.ndarray,
        norm: dict[str, tuple[np.ndarray, np.ndarray]],
        device: torch.device,
        images: tuple[str, ...],
    ) -> None:
        self.device, self.images = device, images
        self.arrays = {m: _to_device(arrays[m], device) for m in sorted(arrays)}
        self.labels = torch.from_numpy(labels.astype(np.int64)).to(device)
        self.norm = {
            m: (torch.from_numpy(mean).to(device), torch.from_numpy(std).to(device))
            for m, (mean, std) in norm.items()
            if m in arrays
        }
        log.info(
            "device cache: %s on %s (%.2f GiB)", ", ".join(self.arrays), device, self.nbytes / 2**30
        )

    def batch(self, rows: torch.Tensor, modalities: list[str]) -> dict[str, torch.Tensor]:
        """The normalised batch of cache ``rows`` (a tensor on the device), by the host
        loader's ``normalise``, so both paths give the same numbers (on a CUDA device up to
        rounding: its division by a scalar multiplies by the reciprocal)."""
        batch: dict[str, torch.Tensor] = {}
        for m in modalities:
            batch[m] = normalise(self.arrays[m][rows], *self.norm[m], image=m in self.images)
        batch["label"] = self.labels[rows]
        batch["index"] = rows
        return batch

    def batches(
        self, rows: np.ndarray, sampler: BatchSampler, modalities: list[str] | None = None
    ) -> DeviceBatches:
        return DeviceBatches(self, rows, sampler, sorted(modalities or self.arrays))

    @property
    def nbytes(self) -> int:
        return sum(a.numel() * a.element_size() for a in self.arrays.values())


class DeviceBatches:
    """An epoch's batches of cache ``rows`` drawn on the device, in the order of ``sampler``
    (the host loader's batch sampler over positions in ``rows``: same seed, same batches).
    Lightning sets the shuffle's epoch through ``batch_sampler.sampler``, as it does for a
    DataLoader. The epoch's order goes to the device once; the batches are slices of it."""

    def __init__(
        self, cache: DeviceCache, rows: np.ndarray, sampler: BatchSampler, modalities: list[str]
    ) -> None:
        if missing := [m for m in modalities if m not in cache.arrays]:
            raise KeyError(f"modalities {missing} are not in the device cache {list(cache.arrays)}")
        self.cache, self.batch_sampler, self.modalities = cache, sampler, modalities
        self.rows = torch.from_numpy(np.asarray(rows, np.int64)).to(cache.device)

    def __len__(self) -> int:
        return len(self.batch_sampler)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        order = torch.as_tensor(list(self.batch_sampler.sampler), dtype=torch.int64)
        rows = self.rows[order.to(self.cache.device)]
        size = self.batch_sampler.batch_size
        ends = len(rows) if not self.batch_sampler.drop_last else len(rows) - len(rows) % size
        for start in range(0, ends, size):
            yield self.cache.batch(rows[start : start + size], self.modalities)
