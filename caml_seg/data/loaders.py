"""DataLoaders over a :class:`~caml_seg.data.torch_dataset.SegmentationDataset`, batches onto a
device, the in-memory frame cache, and class weights from label frequencies."""

from __future__ import annotations

import sys

from caml_seg.core.errors import DataError


def make_loader(ds, batch_size: int, shuffle: bool, device, *, workers: int, seed: int | None = None,
                shard: tuple[int, int] | None = None):
    """A DataLoader over ``ds``, batches of ``batch_size`` (per process), ``workers`` worker processes.

    Training (``shuffle``) draws a new order every epoch: call ``loader.sampler.set_epoch(epoch)``
    first; the order of epoch e is ``randperm(len(ds))`` under the seed ``seed·1000 + e`` (``seed``:
    the run's, which a shuffled loader needs).
    ``shard``: ``(rank, world size)`` of this process in a process group (the engine's, from
    :mod:`caml_seg.core.distributed`; None: the whole data): this process takes its part of the data — in training every world-th frame of that order (torch's DistributedSampler, which pads
    the order to a multiple of the world size so that every process makes as many steps); in
    evaluation every world-th *batch* of the single-process batching, so that each batch, and so
    each prediction, is exactly the one a single process computes: confusion matrices summed over
    the processes equal the single-process one, count for count.
    """
    import torch
    from torch.utils.data import BatchSampler, DataLoader, DistributedSampler, SequentialSampler

    from caml_seg.data.torch_dataset import collate

    if shuffle and seed is None:
        raise ValueError("a shuffled loader needs the run's seed")
    rank, world = shard if shard is not None else (0, 1)
    batch = batch_size
    # a dataset already decoded into its FrameCache is served from memory by the training
    # process itself: a worker would only add a copy through shared memory and take a core
    workers = 0 if getattr(ds, "cached", False) else workers
    if shuffle:
        sampler = DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=seed * 1000)
        drop_last = len(sampler) > batch
        n_batches = len(sampler) // batch if drop_last else -(-len(sampler) // batch)
    else:
        batches = list(BatchSampler(SequentialSampler(ds), batch, drop_last=False))[rank::world]
        n_batches = len(batches)
    if n_batches <= 1:  # (a small evaluation set) a worker would read it while this process waits
        workers = 0
    common = dict(
        num_workers=workers,
        collate_fn=collate,
        pin_memory=device.type == "cuda",
        persistent_workers=workers > 0,
        prefetch_factor=4 if workers > 0 else None,
        worker_init_fn=_worker_init if workers > 0 else None,
        multiprocessing_context="fork" if workers > 0 and sys.platform == "linux" else None,
        generator=torch.Generator().manual_seed(seed) if workers > 0 and seed is not None else None,
    )
    if shuffle:
        return DataLoader(ds, batch_size=batch, sampler=sampler, drop_last=drop_last, **common)
    return DataLoader(ds, batch_sampler=batches, **common)


CLASS_WEIGHTS = ("none", "median_freq", "inv_sqrt")


def weights_from_counts(counts, kind: str) -> list[float]:
    """Per-class loss weights from per-class labelled-pixel ``counts``, with f_c = counts / Σ counts:
    ``median_freq`` w_c = median(f) / f_c (Eigen & Fergus), ``inv_sqrt`` w_c = 1 / sqrt(f_c); then
    scaled so that the average weight per labelled pixel, Σ f_c w_c, is 1. Classes with no pixels
    get 0 (they contribute no pixels anyway). ``counts`` must hold at least one pixel."""
    import numpy as np

    if kind not in ("median_freq", "inv_sqrt"):
        raise ValueError(f"unknown class weighting {kind!r}; known: median_freq, inv_sqrt")
    counts = np.asarray(counts, dtype=np.float64)
    if counts.sum() <= 0:
        raise ValueError("no labelled pixels to compute class weights from")
    f = counts / counts.sum()
    w = np.zeros(len(f))
    seen = counts > 0
    w[seen] = np.median(f[seen]) / f[seen] if kind == "median_freq" else 1.0 / np.sqrt(f[seen])
    w /= float((f * w).sum())
    return [float(x) for x in w]


def class_weights(ds, kind: str, num_classes: int) -> list[float]:
    """Per-class loss weights from the pixel counts of ``ds``'s labels (ignore excluded), by
    :func:`weights_from_counts` (``median_freq`` or ``inv_sqrt``)."""
    import numpy as np

    counts = np.zeros(num_classes, np.int64)
    for i in range(len(ds)):
        try:
            label = ds.raw(i)["label"]
        except DataError:
            if ds.skips is None:
                raise
            continue  # counted where the loader meets it
        if label is not None:
            counts += np.bincount(label[label < num_classes].ravel(), minlength=num_classes)[:num_classes]
    if counts.sum() == 0:
        raise DataError(ds.root, "no labelled pixels to compute class weights from")
    return weights_from_counts(counts, kind)


def cache_into_memory(cache, datasets, *, threads: int | None = None, progress: bool = False,
                      workers: int | None = None) -> bool:
    """Decode ``datasets`` into ``cache`` when they fit its budget (then their loaders read
    memory; ``threads`` decode); False, and the datasets decode PNGs per epoch (with ``workers``
    loader processes, for the message), when there is no cache or too little."""
    if cache is None or not cache.fits(*datasets):
        if cache is not None and progress:
            need = sum(len(d) * d.frame_bytes() for d in datasets) / 2**30
            print(f"dataset needs {need:.1f} GiB decoded, more than cache_gb={cache.max_bytes / 2**30:g}: "
                  f"decoding PNGs every epoch" + (f" with {workers} worker(s)" if workers is not None else ""), flush=True)
        return False
    before, seconds = len(cache), 0.0
    for d in datasets:
        seconds += d.fill_cache(threads=threads or None)
        d.cached = True
    if progress and len(cache) > before:
        print(f"decoded {len(cache) - before} images into memory in {seconds:.1f} s "
              f"({cache.nbytes / 2**20:.0f} MiB cached)", flush=True)
    return True


def _worker_init(_worker_id: int) -> None:
    import torch

    torch.set_num_threads(1)  # decoding is per-sample; one thread each avoids oversubscription


def to_device(batch: dict, device, channels_last: bool = False) -> dict:
    import torch

    fmt = torch.channels_last if channels_last else torch.contiguous_format
    nb = device.type == "cuda"
    return {
        "inputs": {r: {m: x.to(device, non_blocking=nb, memory_format=fmt) for m, x in d.items()}
                   for r, d in batch["inputs"].items()},
        "present": {r: {m: p.to(device, non_blocking=nb) for m, p in d.items()} for r, d in batch["present"].items()},
        "label": batch["label"].to(device, non_blocking=nb),
        **({"aux_label": {r: y.to(device, non_blocking=nb) for r, y in batch["aux_label"].items()}}
           if "aux_label" in batch else {}),
    }
