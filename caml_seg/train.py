"""Training: the teacher stage (cross-entropy), then the distillation stage (``kd_loss``).

``train(config)`` runs a whole variant into a run folder::

    <run>/config.yaml      every resolved setting, the split and the dataset actually used
    <run>/teacher.pt       best teacher (by validation mIoU); teacher_last.pt: for --resume (written
                           every checkpoint_every epochs / checkpoint_minutes, and after the last epoch)
    <run>/student.pt       best student (the deployed model);  student_last.pt likewise
    <run>/metrics.jsonl    one line per epoch and stage
    <run>/eval.json        the best student on the validation split (caml_seg.evaluate)

Configuration is layered: ``configs/default.yaml`` < ``--preset`` < ``--config FILE`` <
command-line options < ``key=value`` overrides. Unknown keys are errors.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import sys
import time
from importlib import resources
from pathlib import Path

import yaml

from caml_seg import distributed, precision
from caml_seg.errors import DataError, UsageError
from caml_seg.input_subsets import drop_inputs

PRESETS = ("default", "paper")


# --------------------------------------------------------------------------- configuration


def preset_config(name: str) -> dict:
    """The settings of a preset: default.yaml, with the preset's file on top."""
    if name not in PRESETS:
        raise UsageError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    cfg = yaml.safe_load(resources.files("caml_seg.configs").joinpath("default.yaml").read_text())
    if name != "default":
        cfg.update(yaml.safe_load(resources.files("caml_seg.configs").joinpath(f"{name}.yaml").read_text()))
    return cfg


def _coerce(key: str, value, default):
    """Check ``value`` against the type of the default setting (ints may stand for floats)."""
    if value is None or default is None:
        return value
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise UsageError(f"config key {key!r} must be true or false, got {value!r}")
    if isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise UsageError(f"config key {key!r} must be an integer, got {value!r}")
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)  # YAML 1.1 reads "1e-3" as a string
            except ValueError:
                pass
        raise UsageError(f"config key {key!r} must be a number, got {value!r}")
    if isinstance(default, str):
        return str(value)
    return value


#: keys a written config.yaml holds besides the settings: how it was made, what the run found
RECORD_KEYS = ("preset", "run")


def merge_config(cfg: dict, updates: dict, source: str) -> dict:
    defaults = preset_config("default")
    out = dict(cfg)
    for key, value in updates.items():
        if key in RECORD_KEYS:
            continue
        if key not in defaults:
            raise UsageError(f"unknown config key {key!r} (from {source}); known keys: {', '.join(sorted(defaults))}")
        out[key] = _coerce(key, value, defaults[key])
    return out


def parse_overrides(items: list[str]) -> dict:
    """``["epochs=3", "lr=1e-4"]`` → ``{"epochs": 3, "lr": 1e-4}`` (values parsed as YAML)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UsageError(f"expected key=value, got {item!r}")
        try:
            out[key.strip()] = yaml.safe_load(value) if value != "" else None
        except yaml.YAMLError:
            out[key.strip()] = value
    return out


def load_config_file(path: str | Path) -> dict:
    path = Path(path)
    try:
        obj = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise DataError(path, "config file not found") from None
    except yaml.YAMLError as exc:
        raise DataError(path, f"is not valid YAML ({exc})") from None
    if obj is None:
        return {}
    if not isinstance(obj, dict):
        raise DataError(path, "a config file must be a YAML mapping of config keys")
    return obj


def resolve_config(preset: str = "default", config_file=None, options: dict | None = None,
                   overrides: list[str] | None = None) -> dict:
    """The layered configuration (module docstring); ``options`` are the CLI's named flags."""
    cfg = preset_config(preset)
    if config_file:
        cfg = merge_config(cfg, load_config_file(config_file), str(config_file))
    if options:
        cfg = merge_config(cfg, {k: v for k, v in options.items() if v is not None}, "command line")
    if overrides:
        cfg = merge_config(cfg, parse_overrides(overrides), "key=value")
    cfg["preset"] = preset
    return validate_config(cfg)


def validate_config(cfg: dict) -> dict:
    from caml_seg.models import VARIANTS
    from caml_seg.models.decoder import DECODERS

    if cfg.get("variant") not in VARIANTS:
        raise UsageError(f"--variant must be one of {', '.join(VARIANTS)} (got {cfg.get('variant')!r})")
    if cfg["decoder"] not in DECODERS:
        raise UsageError(f"decoder must be one of {', '.join(DECODERS)} (got {cfg['decoder']!r})")
    for key in ("epochs", "batch_size", "size"):
        if cfg[key] < 1:
            raise UsageError(f"{key} must be at least 1 (got {cfg[key]})")
    for key in ("teacher_epochs", "student_epochs"):
        if cfg[key] is not None and (not isinstance(cfg[key], int) or cfg[key] < 0):
            raise UsageError(f"{key} must be null or an integer ≥ 0 (got {cfg[key]!r})")
    if cfg["size"] < 32:
        raise UsageError(f"size must be at least 32 pixels (the encoder's stride), got {cfg['size']}")
    if cfg["workers"] < 0:
        raise UsageError(f"workers must be ≥ 0 (got {cfg['workers']})")
    if cfg["checkpoint_every"] < 0:
        raise UsageError(f"checkpoint_every must be ≥ 0 epochs (0: by time only), got {cfg['checkpoint_every']}")
    if cfg["checkpoint_minutes"] < 0:
        raise UsageError(f"checkpoint_minutes must be ≥ 0 (0: by epochs only), got {cfg['checkpoint_minutes']}")
    if cfg["cache_gb"] < 0:
        raise UsageError(f"cache_gb must be ≥ 0 (got {cfg['cache_gb']})")
    if not cfg["lr"] > 0:
        raise UsageError(f"lr must be positive (got {cfg['lr']})")
    if not 0.0 <= cfg["alpha"] <= 1.0:
        raise UsageError(f"alpha must be in [0, 1] (got {cfg['alpha']})")
    if not cfg["temperature"] > 0:
        raise UsageError(f"temperature must be positive (got {cfg['temperature']})")
    if not 0.0 <= cfg["agent_dropout"] < 1.0:
        raise UsageError(f"agent_dropout must be in [0, 1) (got {cfg['agent_dropout']})")
    if cfg["class_weights"] not in CLASS_WEIGHTS:
        raise UsageError(f"class_weights must be one of {', '.join(CLASS_WEIGHTS)} (got {cfg['class_weights']!r})")
    if not 0.0 <= cfg["input_dropout"] < 1.0:
        raise UsageError(f"input_dropout must be in [0, 1) (got {cfg['input_dropout']})")
    if not 0.0 < cfg["val_fraction"] < 1.0:
        raise UsageError(f"val_fraction must be in (0, 1) (got {cfg['val_fraction']})")
    for key in ("train_sequences", "val_sequences"):
        v = cfg[key]
        if isinstance(v, str):
            cfg[key] = [s for s in v.split(",") if s]
        elif v is not None and not (isinstance(v, list) and all(isinstance(s, str) for s in v)):
            raise UsageError(f"{key} must be a list of sequence names (got {v!r})")
    if cfg["variant"] == "fcn" and cfg["teacher"]:
        raise UsageError("variant fcn has no teacher: drop --teacher")
    return cfg


def stage_epochs(cfg: dict, stage: str) -> int:
    v = cfg[f"{stage}_epochs"]
    return cfg["epochs"] if v is None else v


# --------------------------------------------------------------------------- data


def split_sequences(sequences: list[str], cfg: dict, frame_indices=None) -> dict:
    """Train/validation split by sequence (the last ones validate unless the config lists them).

    A dataset of one sequence is split by frames instead: its last ``ceil(val_fraction · n)``
    frames, one contiguous tail, validate and the frames before them train, written as the
    selectors ``seq[:k]`` / ``seq[k:]`` (:func:`~caml_seg.data.torch_dataset.parse_selection`).
    ``frame_indices(seq)`` gives that sequence's frame indices (needed only then). Its score is
    optimistic: the held-out frames come from the world the model trained in.
    """
    from caml_seg.data.torch_dataset import parse_selection

    train, val = cfg["train_sequences"], cfg["val_sequences"]
    for name in (train or []) + (val or []):
        parse_selection(name, sequences)  # a name of the dataset or seq[lo:hi], else a UsageError
    if val is None and train is None and len(sequences) == 1 and frame_indices is not None:
        seq = sequences[0]
        indices = sorted(frame_indices(seq))
        if len(indices) < 2:
            raise UsageError(f"the dataset has one sequence ({seq}) of {len(indices)} frame(s): nothing to hold "
                             "out for validation; generate more frames or sequences")
        k = min(len(indices) - 1, max(1, math.ceil(cfg["val_fraction"] * len(indices))))
        cut = indices[-k]
        return {"by": "frames", "train": [f"{seq}[:{cut}]"], "val": [f"{seq}[{cut}:]"]}
    if val is None and train is not None and any(name not in sequences for name in train):
        val = _complement(sequences, train)  # train lists parts of sequences: the rest validates
    if val is None:
        if len(sequences) < 2 and train is None:
            raise UsageError(
                f"the dataset has {len(sequences)} sequence(s); a split by sequence needs at least 2 "
                "(or set val_sequences= and train_sequences= explicitly)"
            )
        pool = [s for s in sequences if s not in (train or [])] or sequences
        k = max(1, math.ceil(cfg["val_fraction"] * len(sequences)))
        val = pool[-k:]
    if train is None:
        train = _complement(sequences, val)
    if not train:
        raise UsageError("no sequences left for training after the validation split")
    return {"by": "sequence", "train": list(train), "val": list(val)}


def _complement(sequences: list[str], val: list[str]) -> list[str]:
    """The selectors of every frame of ``sequences`` that ``val`` (names or ``seq[lo:hi]``) leaves out."""
    from caml_seg.data.torch_dataset import parse_selection

    taken: dict[str, list[tuple]] = {}
    for name in val:
        seq, lo, hi = parse_selection(name, sequences)
        taken.setdefault(seq, []).append((lo or 0, hi))
    out = []
    for seq in sequences:
        if seq not in taken:
            out.append(seq)
            continue
        start = 0
        for lo, hi in sorted(taken[seq], key=lambda r: r[0]):
            if lo > start:
                out.append(f"{seq}[{start or ''}:{lo}]")
            if hi is None:
                start = None
                break
            start = max(start, hi)
        if start is not None:
            out.append(f"{seq}[{start}:]" if start else seq)
    return out


def stage_needs(variant: str, stage: str, student_depth: bool = False) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Roles and modalities a stage must load (the student stage also feeds the teacher)."""
    from caml_seg.models import VARIANTS, stage_inputs

    spec = VARIANTS[variant]
    inputs = stage_inputs(variant, "student", student_depth)
    if stage == "teacher" or (stage == "student" and spec["teacher"] is not None):
        inputs += spec["teacher"]
    roles = tuple(dict.fromkeys(r for r, _ in inputs))
    mods = tuple(dict.fromkeys(m for _, m in inputs))
    return roles, mods


def make_loader(ds, cfg: dict, shuffle: bool, device, shard: bool = False):
    """A DataLoader over ``ds``, batches of ``cfg["batch_size"]`` (per process).

    Training (``shuffle``) draws a new order every epoch: call ``loader.sampler.set_epoch(epoch)``
    first; the order of epoch e is ``randperm(len(ds))`` under the seed ``seed·1000 + e``.
    ``shard``: in a process group (:mod:`caml_seg.distributed`) this process takes its part of the
    data — in training every world-th frame of that order (torch's DistributedSampler, which pads
    the order to a multiple of the world size so that every process makes as many steps); in
    evaluation every world-th *batch* of the single-process batching, so that each batch, and so
    each prediction, is exactly the one a single process computes: confusion matrices summed over
    the processes equal the single-process one, count for count.
    """
    import torch
    from torch.utils.data import BatchSampler, DataLoader, DistributedSampler, SequentialSampler

    from caml_seg.data.torch_dataset import collate

    rank, world = (distributed.rank(), distributed.world_size()) if shard else (0, 1)
    batch = cfg["batch_size"]
    # a dataset already decoded into its FrameCache is served from memory by the training
    # process itself: a worker would only add a copy through shared memory and take a core
    workers = 0 if getattr(ds, "cached", False) else cfg["workers"]
    common = dict(
        num_workers=workers,
        collate_fn=collate,
        pin_memory=device.type == "cuda",
        persistent_workers=workers > 0,
        prefetch_factor=4 if workers > 0 else None,
        worker_init_fn=_worker_init if workers > 0 else None,
        multiprocessing_context="fork" if workers > 0 and sys.platform == "linux" else None,
        generator=torch.Generator().manual_seed(cfg["seed"]) if workers > 0 else None,
    )
    if shuffle:
        sampler = DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=cfg["seed"] * 1000)
        return DataLoader(ds, batch_size=batch, sampler=sampler, drop_last=len(sampler) > batch, **common)
    batches = list(BatchSampler(SequentialSampler(ds), batch, drop_last=False))[rank::world]
    return DataLoader(ds, batch_sampler=batches, **common)


CLASS_WEIGHTS = ("none", "median_freq", "inv_sqrt")


def class_weights(ds, kind: str, num_classes: int) -> list[float]:
    """Per-class loss weights from the pixel frequencies f_c of ``ds``'s labels (ignore excluded):
    ``median_freq`` w_c = median(f) / f_c (Eigen & Fergus), ``inv_sqrt`` w_c = 1 / sqrt(f_c); then
    scaled so that the average weight per labelled pixel, Σ f_c w_c, is 1. Classes absent from
    ``ds`` get 0 (they contribute no pixels anyway)."""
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
    f = counts / counts.sum()
    w = np.zeros(num_classes)
    seen = counts > 0
    w[seen] = np.median(f[seen]) / f[seen] if kind == "median_freq" else 1.0 / np.sqrt(f[seen])
    w /= float((f * w).sum())
    return [float(x) for x in w]


def cache_into_memory(cache, datasets, cfg: dict) -> bool:
    """Decode ``datasets`` into ``cache`` when they fit its budget (then their loaders read
    memory); False, and the datasets decode PNGs per epoch, when there is no cache or too little."""
    if cache is None or not cache.fits(*datasets):
        if cache is not None and cfg["progress"]:
            need = sum(len(d) * d.frame_bytes() for d in datasets) / 2**30
            print(f"dataset needs {need:.1f} GiB decoded, more than cache_gb={cfg['cache_gb']}: "
                  f"decoding PNGs every epoch with {cfg['workers']} worker(s)", flush=True)
        return False
    before, seconds = len(cache), 0.0
    for d in datasets:
        seconds += d.fill_cache(threads=cfg["threads"] or None)
        d.cached = True
    if cfg["progress"] and len(cache) > before:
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
    }


def augment(batch: dict, generator) -> dict:
    """Training-time augmentation on a batch (any device): per sample, a horizontal flip of every
    image and the label together (a mirrored world, consistent for both robots), and per robot a
    brightness/contrast jitter of RGB (in ImageNet-normalised units). Depth is only flipped."""
    import torch

    label = batch["label"]
    b = label.shape[0]
    flip = (torch.rand(b, generator=generator) < 0.5).to(label.device)

    def mirror(x):
        return torch.where(flip.view(-1, *([1] * (x.dim() - 1))), x.flip(-1), x)

    inputs = {}
    for role, mods in batch["inputs"].items():
        inputs[role] = {}
        for m, x in mods.items():
            x = mirror(x)
            if m == "rgb":
                gain = (0.8 + 0.4 * torch.rand(b, 1, 1, 1, generator=generator)).to(x.device, x.dtype)
                shift = (0.4 * torch.rand(b, 1, 1, 1, generator=generator) - 0.2).to(x.device, x.dtype)
                x = x * gain + shift
            inputs[role][m] = x
    return {**batch, "inputs": inputs, "label": mirror(label)}


def drop_agents(present: dict, p: float, generator) -> dict:
    """Mark the aerial robot absent in a random fraction ``p`` of the samples (training only)."""
    import torch

    if p <= 0 or "aerial" not in present:
        return present
    some = next(iter(present["aerial"].values()))
    drop = (torch.rand(some.shape[0], generator=generator) < p).to(some.device)
    out = dict(present)
    out["aerial"] = {m: v & ~drop for m, v in present["aerial"].items()}
    return out


# --------------------------------------------------------------------------- running


def select_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"device {name!r} asked for, but CUDA is not available")
    return dev


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (torch's on every device)."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


#: the random streams of a stage. Each one is seeded afresh from (seed, stage, epoch, stream,
#: rank) when it is used, so that what an epoch draws depends on nothing drawn before it: a resumed
#: run draws exactly what the uninterrupted one did. (The frame order, seed·1000 + epoch, is the
#: DistributedSampler's own; see make_loader.)
STREAMS = ("init", "global", "inputs", "augment")


def stream_seed(seed: int, stage: str, epoch: int, stream: str, rank: int = 0) -> int:
    """The seed of ``stream`` (see STREAMS) in ``epoch`` of ``stage`` on process ``rank``."""
    import numpy as np

    key = [seed % 2**64, ("teacher", "student").index(stage), epoch, STREAMS.index(stream), rank]
    return int(np.random.SeedSequence(key).generate_state(1, np.uint64)[0])


def default_run_dir(variant: str) -> Path:
    return Path("runs") / f"{variant}-{time.strftime('%Y%m%d-%H%M%S')}"


def _append_jsonl(path: Path, obj: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(obj) + "\n")
        f.flush()


def _resume_metrics(run_dir: Path, stages: list[str], path: Path) -> None:
    """Make ``metrics.jsonl`` hold one line per epoch the last checkpoints hold, no more, no
    fewer: drop the lines of epochs an interrupted run did not checkpoint, and put back the line
    of a checkpointed epoch whose line the kill prevented (from the checkpoint; its
    ``checkpoint_s`` is then null). Also removes the temporary files of an interrupted write."""
    import torch

    for tmp in run_dir.glob(".*.tmp*"):
        tmp.unlink()
    last = {}
    for st in stages:
        p = run_dir / f"{st}_last.pt"
        if p.exists():  # mmap: the header without reading the weights
            last[st] = torch.load(p, map_location="cpu", weights_only=True, mmap=True)
    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()] if path.exists() else []
    rows = [r for r in rows if r.get("epoch", 0) <= (last[r["stage"]]["epoch"] if r.get("stage") in last else 0)]
    for st, ckpt in last.items():
        line = ckpt.get("metrics")
        if line and not any(r.get("stage") == st and r.get("epoch") == line["epoch"] for r in rows):
            rows.append(line)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)


def _write_yaml_atomic(path: Path, obj: dict) -> None:
    from caml_seg.data.format import write_bytes_atomic

    write_bytes_atomic(path, yaml.safe_dump(obj, sort_keys=False).encode())


def make_adam(params, cfg: dict):
    """Adam, fused where this torch supports it (on CPU 4× faster than the per-tensor loop)."""
    import torch

    params = list(params)
    try:
        return torch.optim.Adam(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"], fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])


class Stage:
    """One stage (teacher or student): model, optimiser, schedule, data, checkpoints."""

    #: Callbacks ``fn(stage, event, **info)``, called in every process at these points (tests
    #: inject faults and read the state through them, see tests/run_caml_seg.py): ``"step"``
    #: (``steps=n``: after the n-th optimisation step of the stage in this process),
    #: ``"validated"`` (``epoch=e``, ``confusion``: the validation matrix summed over the
    #: processes), ``"before-last"`` (``epoch=e``: the best checkpoint is written, the last not
    #: yet) and ``"before-metrics"`` (``epoch=e``: the last checkpoint is written, the metrics
    #: line not yet).
    callbacks: list = []

    def notify(self, event: str, **info) -> None:
        for fn in Stage.callbacks:
            fn(self, event, **info)

    def __init__(self, name, cfg, run_dir, train_ds, val_ds, classes, device, teacher=None):
        import torch

        from caml_seg.models import build_model, stage_inputs

        self.name, self.cfg, self.run_dir, self.device = name, cfg, run_dir, device
        self.classes = classes
        self.epochs = stage_epochs(cfg, name)
        self.teacher = teacher
        self.class_weight = None  # (C,) tensor from class_weights(), or None: every pixel weighs 1
        seed_everything(stream_seed(cfg["seed"], name, 0, "init"))  # the same initial weights in every process
        custom = name == "student" and cfg["student_depth"]
        self.model = build_model(
            cfg["variant"], name, len(classes), decoder=cfg["decoder"], heads=cfg["heads"],
            depth_max=cfg["depth_max"], pretrained=cfg["pretrained"], encoder=cfg["encoder"],
            inputs=stage_inputs(cfg["variant"], name, student_depth=True) if custom else None,
        ).to(device)
        # mixed precision and memory format: caml_seg.precision decides for every command alike
        self.amp_dtype = precision.autocast_dtype(device, cfg["amp"])
        self.channels_last = precision.use_channels_last(device, cfg["channels_last"], self.amp_dtype)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        # self.model is the bare model (checkpoints, evaluation); self.net what the training step
        # calls: the model itself, or under torchrun its DistributedDataParallel wrapper, which
        # averages the gradients over the processes. Unused parameters are looked for because an
        # input absent from a whole batch (agent/input dropout, a robot missing) skips its encoder.
        self.net = self.model
        if distributed.world_size() > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(self.model, device_ids=[device.index] if device.type == "cuda" else None,
                                               find_unused_parameters=True)
        self.optimizer = make_adam(self.model.parameters(), cfg)
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=max(1, self.epochs),
                                                                    eta_min=cfg["min_lr"])
        self.scaler = torch.amp.GradScaler("cuda", enabled=precision.needs_grad_scaler(device, self.amp_dtype))
        self.dropout_gen = torch.Generator()
        self.augment_gen = torch.Generator()
        self.train_loader = make_loader(train_ds, cfg, shuffle=True, device=device, shard=True)
        self.val_loader = make_loader(val_ds, cfg, shuffle=False, device=device, shard=True)
        self.steps = 0  # optimisation steps in this process (the test hook's clock)
        self.start_epoch = 0
        self.best = -math.inf
        self.last_path = run_dir / f"{name}_last.pt"
        self.best_path = run_dir / f"{name}.pt"
        self.pending_best = None  # the best epoch's checkpoint, held in memory until the next save

    # checkpoints --------------------------------------------------------------------------

    def checkpoint(self, epoch: int, val_miou: float, full: bool, metrics: dict | None = None,
                   copy: bool = False) -> dict:
        """The stage's checkpoint: weights and what loading needs; ``full`` adds the optimiser,
        schedule and scaler state that ``--resume`` needs. ``copy``: tensors that training will not
        change afterwards (to hold in memory)."""
        ckpt = {
            "build": dict(self.model.build_args),
            "inputs": [list(x) for x in self.model.inputs],
            "classes": self.classes,
            "size": self.cfg["size"],
            "epoch": epoch,
            "epochs": self.epochs,
            "val_miou": None if math.isnan(val_miou) else float(val_miou),
            "best_val_miou": None if self.best == -math.inf else float(self.best),
            "state_dict": {k: v.detach().to("cpu", copy=copy).contiguous() for k, v in self.model.state_dict().items()},
        }
        if full:
            ckpt["optimizer"] = self.optimizer.state_dict()
            ckpt["scheduler"] = self.scheduler.state_dict()
            ckpt["scaler"] = self.scaler.state_dict()
            # the epoch's metrics line, for a run killed after this file and before metrics.jsonl
            ckpt["metrics"] = metrics
        return ckpt

    def try_resume(self) -> bool:
        """Continue from ``<stage>_last.pt``; True when this stage is already complete."""
        from caml_seg.models.checkpoint import read_checkpoint

        if not self.last_path.exists():
            return False
        ckpt = read_checkpoint(self.last_path)
        self.model.load_state_dict(ckpt["state_dict"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        if self.epochs != ckpt["epochs"]:
            # more (or fewer) epochs than first planned: stretch the cosine to the new length
            self.scheduler.T_max = max(1, self.epochs)
        self.scaler.load_state_dict(ckpt["scaler"])
        self.start_epoch = int(ckpt["epoch"])
        self.best = -math.inf if ckpt.get("best_val_miou") is None else float(ckpt["best_val_miou"])
        return self.start_epoch >= self.epochs

    # loops --------------------------------------------------------------------------------

    def loss(self, batch) -> tuple:
        import torch

        from caml_seg.losses import cross_entropy, kd_loss

        present = drop_agents(batch["present"], self.cfg["agent_dropout"], self.dropout_gen)
        if self.name == "student":
            present = drop_inputs(present, self.model.inputs, self.cfg["input_dropout"], self.dropout_gen)
        # the networks run under autocast; the losses (log-softmax, the KD's KL at temperature T)
        # are computed in fp32 from fp32 logits
        with precision.autocast(self.device, self.amp_dtype):
            logits = self.net(batch["inputs"], present)
            if self.teacher is not None:
                with torch.no_grad():
                    t_logits = self.teacher(batch["inputs"], batch["present"])
        if self.teacher is None:
            return cross_entropy(logits.float(), batch["label"], weight=self.class_weight)
        return kd_loss(logits.float(), t_logits.float(), batch["label"], temperature=self.cfg["temperature"],
                       alpha=self.cfg["alpha"], weight=self.class_weight,
                       weight_kd=bool(self.cfg["kd_class_weights"]))

    def step(self, batch: dict) -> tuple[float, int]:
        """One optimisation step on a collated batch; returns (loss, frames)."""
        batch = to_device(batch, self.device, self.channels_last)
        if self.cfg["augment"]:
            batch = augment(batch, self.augment_gen)
        loss = self.loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.steps += 1
        self.notify("step", steps=self.steps)
        return float(loss.detach()), int(batch["label"].shape[0])

    def train_epoch(self, epoch: int) -> dict:
        import torch
        from tqdm import tqdm

        from caml_seg.data.torch_dataset import take_skips

        self.model.train()
        # every random stream of the epoch from (seed, stage, epoch, rank) only (see STREAMS); the
        # global generators feed the decoder's Dropout2d
        seed, rank = self.cfg["seed"], distributed.rank()
        self.train_loader.sampler.set_epoch(epoch)
        seed_everything(stream_seed(seed, self.name, epoch, "global", rank))
        self.dropout_gen.manual_seed(stream_seed(seed, self.name, epoch, "inputs", rank))
        self.augment_gen.manual_seed(stream_seed(seed, self.name, epoch, "augment", rank))
        total, frames, t0 = 0.0, 0, time.perf_counter()
        bar = tqdm(self.train_loader, desc=f"{self.name} {epoch + 1}/{self.epochs}", unit="batch",
                   disable=not self.cfg["progress"], leave=False, dynamic_ncols=True, file=sys.stderr)
        for batch in bar:
            if not take_skips(batch, getattr(self.train_loader.dataset, "skips", None)):
                continue
            loss, n = self.step(batch)
            total += loss * n
            frames += n
            bar.set_postfix(loss=f"{total / frames:.3f}", fps=f"{frames / (time.perf_counter() - t0):.1f}")
        bar.close()
        distributed.broadcast_buffers(self.model)
        sums = distributed.all_reduce_sum(torch.tensor([total, frames], dtype=torch.float64), self.device)
        total, frames = float(sums[0]), int(sums[1])
        self.scheduler.step()
        dt = time.perf_counter() - t0
        return {"train_loss": total / max(frames, 1), "frames_per_s": frames / dt if dt > 0 else 0.0, "train_s": dt}

    def save_due(self, epoch: int) -> bool:
        """Whether the resumable state is written after ``epoch`` (1-based): at the stage's last
        epoch, every ``checkpoint_every`` epochs, and once ``checkpoint_minutes`` have passed since
        the last write."""
        every, minutes = self.cfg["checkpoint_every"], self.cfg["checkpoint_minutes"]
        return (epoch >= self.epochs or (every > 0 and epoch % every == 0)
                or (minutes > 0 and time.monotonic() - self.saved_at >= 60.0 * minutes))

    def fit(self, metrics_path: Path) -> None:
        from caml_seg.models.checkpoint import save_checkpoint

        self.saved_at = time.monotonic()
        for epoch in range(self.start_epoch, self.epochs):
            lr = self.optimizer.param_groups[0]["lr"]
            stats = self.train_epoch(epoch)
            t0 = time.perf_counter()
            cm = confusion(self.model, self.val_loader, len(self.classes), self.device,
                           channels_last=self.channels_last, dtype=self.amp_dtype)
            val = cm.compute()
            val_s = time.perf_counter() - t0
            miou = val["miou"]
            improved = not math.isnan(miou) and miou > self.best
            if improved:
                self.best = miou
            line = {"stage": self.name, "epoch": epoch + 1, "lr": lr, **stats,
                    "val_miou": _num(miou), "val_aacc": _num(val["aacc"]), "val_macc": _num(val["macc"]),
                    "val_s": val_s, "checkpoint_s": None, "best": improved}
            self.notify("validated", epoch=epoch + 1, confusion=cm.matrix)
            if not distributed.is_main():
                continue  # the others go on to the next epoch; its first step waits for rank 0
            if improved or (self.pending_best is None and not self.best_path.exists()):
                self.pending_best = self.checkpoint(epoch + 1, miou, full=False, copy=True)
            if self.save_due(epoch + 1):
                # best first, then last, then the metrics line: a kill before the last checkpoint
                # resumes from the previous one and redoes the epochs since exactly (their lines
                # are dropped, see _resume_metrics); a kill after it finds the line in the
                # checkpoint (see train)
                if self.pending_best is not None:
                    save_checkpoint(self.pending_best, self.best_path)
                    self.pending_best = None
                self.notify("before-last", epoch=epoch + 1)
                save_checkpoint(self.checkpoint(epoch + 1, miou, full=True, metrics=dict(line)), self.last_path)
                self.saved_at = time.monotonic()
                self.notify("before-metrics", epoch=epoch + 1)
            line["checkpoint_s"] = time.perf_counter() - t0 - val_s
            _append_jsonl(metrics_path, line)
            if self.cfg["progress"]:
                print(f"{self.name} epoch {epoch + 1}/{self.epochs}: loss {stats['train_loss']:.4f}  "
                      f"val mIoU {100 * miou:.2f}%  {stats['frames_per_s']:.1f} frames/s"
                      + ("  (best)" if improved else ""), flush=True)


def confusion(model, loader, num_classes: int, device, channels_last: bool = False, dtype=None,
              progress: bool = False):
    """The :class:`~caml_seg.metrics.ConfusionMatrix` of ``model`` over ``loader``, summed over the
    processes of a process group (each evaluating its shard, see make_loader's ``shard``)."""
    from caml_seg.evaluate import confusion_matrix

    cm = confusion_matrix(model, loader, num_classes, device, channels_last, dtype, progress,
                          skips=getattr(loader.dataset, "skips", None))
    distributed.all_reduce_sum(cm.matrix, device)
    return cm


def _num(x: float):
    return None if x is None or math.isnan(x) else float(x)


def train(cfg: dict, resume: bool = False) -> Path:
    """Train ``cfg['variant']`` (a resolved config, see :func:`resolve_config`); returns the run folder.

    Started by ``torchrun --nproc_per_node N``, the N processes train one model together
    (DistributedDataParallel; ``batch_size`` is per process) and rank 0 writes the run folder.
    """
    import torch

    if cfg["threads"]:
        torch.set_num_threads(int(cfg["threads"]))
    with distributed.process_group(select_device(cfg["device"])) as device:
        return _train(cfg, resume, device)


def _train(cfg: dict, resume: bool, device) -> Path:
    import torch

    from caml_seg.data.torch_dataset import FrameCache, SegmentationDataset, SkipLog
    from caml_seg.evaluate import write_eval
    from caml_seg.metrics import format_table, world_class_ids
    from caml_seg.models import load_checkpoint, stages_of
    from caml_seg.models.checkpoint import check_classes

    main = distributed.is_main()
    if not main:
        cfg = dict(cfg, progress=False)  # one process speaks: bars and prints on rank 0 only
    run_dir = Path(cfg["out"] or distributed.broadcast_object(str(default_run_dir(cfg["variant"]))))
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise UsageError(f"run folder {run_dir} exists and is not empty: use --resume to continue it, or another --out")
    distributed.barrier()  # every process has looked at the folder before rank 0 writes to it
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
    cfg = dict(cfg, out=str(run_dir))

    if cfg["data"] is None:
        from caml_seg.data.default import ensure_default_dataset

        if main:
            cfg["data"] = str(ensure_default_dataset(progress=cfg["progress"]))
        cfg["data"] = distributed.broadcast_object(cfg["data"])
    data = Path(cfg["data"])
    from caml_seg.data.format import DatasetReader, load_info

    info = load_info(data)
    split = split_sequences(info.sequences, cfg, frame_indices=lambda seq: [
        f["index"] for f in DatasetReader(data, skip_bad=bool(cfg["skip_bad"])).frames(seq)])
    if split["by"] == "frames" and main:
        seq, cut = split["val"][0].rstrip(":]").rsplit("[", 1)
        print(f"caml-seg train: warning: {data} has a single sequence, so {seq}'s frames from {cut} on, a "
              f"contiguous tail, are held out for validation ({split['val'][0]}) and the frames before them train "
              f"({split['train'][0]}). Both come from the same world and tour, so the validation score is "
              "optimistic; for a score on worlds the model has not seen, train on a dataset of several sequences "
              "(caml-seg generate makes 5 by default).", file=sys.stderr, flush=True)
    cfg["run"] = {"split": split, "classes": [c["name"] for c in info.classes], "device": str(device),
                  "dataset": info.name, "torch": str(torch.__version__), "processes": distributed.world_size()}
    if main:
        _write_yaml_atomic(run_dir / "config.yaml", cfg)

    seed_everything(cfg["seed"])
    metrics_path = run_dir / "metrics.jsonl"
    stages = stages_of(cfg["variant"])

    teacher = None
    if cfg["teacher"]:
        src = Path(cfg["teacher"])
        teacher, tinfo = load_checkpoint(src, device)
        if tinfo["variant"] != cfg["variant"] or tinfo["stage"] != "teacher":
            raise UsageError(f"{src} is the {tinfo['variant']} {tinfo['stage']}, not a {cfg['variant']} teacher")
        check_classes(tinfo, info.classes, data)
        if main and src.resolve() != (run_dir / "teacher.pt").resolve():
            shutil.copyfile(src, run_dir / ".teacher.pt.tmp")
            (run_dir / ".teacher.pt.tmp").replace(run_dir / "teacher.pt")
        stages = ["student"]

    if resume and main:
        _resume_metrics(run_dir, stages, metrics_path)

    cache = FrameCache(int(cfg["cache_gb"] * 2**30)) if cfg["cache_gb"] > 0 else None
    skips = SkipLog() if cfg["skip_bad"] else None  # every frame skipped for bad data, once
    for st in stages:
        roles, mods = stage_needs(cfg["variant"], st, cfg["student_depth"])
        common = dict(size=cfg["size"], roles=roles, modalities=mods, clean=cfg["clean"], cache=cache, skips=skips)
        train_ds = SegmentationDataset(data, sequences=split["train"], **common)
        val_ds = SegmentationDataset(data, sequences=split["val"], **common)
        if len(train_ds) == 0 or len(val_ds) == 0:
            raise DataError(data, f"no labelled frames in the {'train' if len(train_ds) == 0 else 'validation'} "
                                  f"sequences {split['train'] if len(train_ds) == 0 else split['val']}")
        cache_into_memory(cache, (train_ds, val_ds), cfg)
        if cfg["class_weights"] != "none" and "class_weights" not in cfg["run"]:
            cfg["run"]["class_weights"] = class_weights(train_ds, cfg["class_weights"], info.num_classes)
            if main:
                _write_yaml_atomic(run_dir / "config.yaml", cfg)
        if st == "student" and cfg["variant"] != "fcn" and teacher is None:
            distributed.barrier()  # rank 0 has written the teacher stage's teacher.pt
            teacher, _ = load_checkpoint(run_dir / "teacher.pt", device)
        stage = Stage(st, cfg, run_dir, train_ds, val_ds, info.classes, device,
                      teacher=teacher if st == "student" else None)
        if "class_weights" in cfg["run"]:
            stage.class_weight = torch.tensor(cfg["run"]["class_weights"], device=device)
        if stage.teacher is not None:
            stage.teacher.eval()
            if stage.channels_last:
                stage.teacher.to(memory_format=torch.channels_last)
        if cfg["progress"]:
            print(f"{cfg['variant']} {st}: {len(train_ds)} train / {len(val_ds)} val frames at {cfg['size']}², "
                  f"{stage.epochs} epochs on {device}", flush=True)
        if resume and stage.try_resume():
            continue
        stage.fit(metrics_path)

    # final evaluation of the deployed model on the validation split (sharded like validation)
    distributed.barrier()  # rank 0 has written student.pt
    model, minfo = load_checkpoint(run_dir / "student.pt", device)
    roles = tuple(dict.fromkeys(r for r, _ in minfo["inputs"]))
    mods = tuple(dict.fromkeys(m for _, m in minfo["inputs"]))
    val_ds = SegmentationDataset(data, sequences=split["val"], size=cfg["size"], roles=roles, modalities=mods,
                                 clean=cfg["clean"], cache=cache, skips=skips)
    cache_into_memory(cache, (val_ds,), cfg)
    dtype = precision.autocast_dtype(device, cfg["amp"])
    channels_last = precision.use_channels_last(device, cfg["channels_last"], dtype)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    result = confusion(model, make_loader(val_ds, cfg, shuffle=False, device=device, shard=True),
                       minfo["num_classes"], device, channels_last=channels_last, dtype=dtype,
                       progress=cfg["progress"]).compute()
    if not main:
        return run_dir
    write_eval(run_dir / "eval.json", result, minfo, agents=list(roles), modalities=list(mods),
               extra={"data": str(data), "split": "val", "sequences": split["val"], "checkpoint": minfo["path"]})
    print(f"\n{cfg['variant']} student on the validation split ({', '.join(split['val'])}), "
          f"inputs {', '.join(f'{r}/{m}' for r, m in minfo['inputs'])}:")
    print(format_table(result, [c["name"] for c in minfo["classes"]], world_class_ids(info.meta, info.num_classes)))
    if skips is not None:
        print(f"caml-seg train: {skips.report()}", file=sys.stderr)
    print(f"run folder: {run_dir}", flush=True)
    return run_dir
