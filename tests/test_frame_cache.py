"""The in-memory frame cache: what training reads from memory equals what it would decode from the
PNGs, the budget is a hard bound, and a run that does not fit falls back to decoding per epoch;
loaders fork workers only where they can read ahead."""

from __future__ import annotations

import json

import torch

from caml_seg.cli import main
from caml_seg.data.torch_dataset import FrameCache, SegmentationDataset


def _same(a, b):
    for role in a["inputs"]:
        for m in a["inputs"][role]:
            assert torch.equal(a["inputs"][role][m], b["inputs"][role][m]), (role, m)
            assert torch.equal(a["present"][role][m], b["present"][role][m]), (role, m)
    assert torch.equal(a["label"], b["label"])
    assert a["meta"] == b["meta"]


def test_cached_samples_equal_decoded_ones(tiny_dataset):
    plain = SegmentationDataset(tiny_dataset, size=48)
    cache = FrameCache(2**30)
    cached = SegmentationDataset(tiny_dataset, size=48, cache=cache)
    cached.fill_cache(threads=2)
    # 2 robots × (rgb + depth) + the label, per frame (the toy world has no absent frames)
    assert len(cache) == len(cached) * 5
    assert cache.nbytes == len(cached) * cached.frame_bytes() == len(cached) * 48 * 48 * (3 + 2 + 3 + 2 + 1)
    for i in range(len(plain)):
        _same(plain[i], cached[i])
    # a second dataset over the same frames and size (the student stage, the validation split)
    # reads the same entries instead of adding its own
    again = SegmentationDataset(tiny_dataset, size=48, roles=("ground",), modalities=("rgb",), cache=cache)
    n = len(cache)
    again.fill_cache()
    assert len(cache) == n
    # another size is another entry
    other = SegmentationDataset(tiny_dataset, size=32, roles=("ground",), modalities=("rgb",), cache=cache)
    other.fill_cache()
    assert len(cache) == n + 2 * len(other)


def test_cache_never_exceeds_its_budget(tiny_dataset):
    ds = SegmentationDataset(tiny_dataset, size=48, roles=("ground",), modalities=("rgb",))
    budget = 48 * 48 * 3 * 5 + 100  # room for five RGB images, not more
    ds.cache = FrameCache(budget)
    assert not ds.cache.fits(ds)
    ds.fill_cache(threads=1)
    assert ds.cache.nbytes <= budget
    plain = SegmentationDataset(tiny_dataset, size=48, roles=("ground",), modalities=("rgb",))
    for i in range(len(ds)):  # frames past the budget are decoded, and still right
        _same(plain[i], ds[i])


def test_training_with_and_without_the_cache_gives_the_same_weights(tiny_dataset, tmp_path):
    """Same seed, same data: serving frames from memory changes nothing about training."""
    common = ["--variant", "fcn", "--data", str(tiny_dataset)]
    tiny = ["epochs=1", "size=48", "batch_size=4", "progress=false", "encoder=tiny"]
    assert main(["train", *common, "--out", str(tmp_path / "mem"), *tiny, "cache_gb=1", "workers=1"]) == 0
    assert main(["train", *common, "--out", str(tmp_path / "png"), *tiny, "cache_gb=0", "workers=0"]) == 0
    a = torch.load(tmp_path / "mem" / "student.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "png" / "student.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ea = json.loads((tmp_path / "mem" / "eval.json").read_text())
    eb = json.loads((tmp_path / "png" / "eval.json").read_text())
    assert ea["miou"] == eb["miou"]


def test_a_loader_forks_workers_only_where_they_can_read_ahead(tiny_dataset):
    """Workers read the batches after the one this process waits for: none for a cached dataset
    (it is in memory) or for a single batch (this process reads it in the same time)."""
    from caml_seg.data.loaders import cache_into_memory, make_loader

    cpu = torch.device("cpu")
    plain = SegmentationDataset(tiny_dataset, sequences=["seq_000"], size=32, roles=("ground",), modalities=("rgb",))
    assert len(plain) == 8
    for shuffle in (False, True):
        one = make_loader(plain, 8, shuffle, cpu, workers=2, seed=0)
        two = make_loader(plain, 4, shuffle, cpu, workers=2, seed=0)
        assert (len(one), one.num_workers) == (1, 0) and (len(two), two.num_workers) == (2, 2)
    sharded = make_loader(plain, 4, False, cpu, workers=2, shard=(1, 2))  # this process: 1 of the 2 batches
    assert (len(sharded), sharded.num_workers) == (1, 0)
    cache = FrameCache(2**30)
    cached = SegmentationDataset(tiny_dataset, sequences=["seq_000"], size=32, roles=("ground",), modalities=("rgb",),
                                 cache=cache)
    assert cache_into_memory(cache, [cached], threads=1)
    assert make_loader(cached, 4, False, cpu, workers=2).num_workers == 0
    # what a worker reads is what this process reads
    a, b = next(iter(make_loader(plain, 4, False, cpu, workers=1))), next(iter(make_loader(plain, 4, False, cpu, workers=0)))
    assert torch.equal(a["inputs"]["ground"]["rgb"], b["inputs"]["ground"]["rgb"]) and torch.equal(a["label"], b["label"])
