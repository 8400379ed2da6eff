"""``caml-seg bench``: what each deployed student costs — parameters, FLOPs, latency, bytes sent.

All rows are measured in one run on one device, so ratios between variants are meaningful. The
models are built as ``--preset paper`` builds them (the stride-32 ``fcn32s`` head, 224²):

- ``latency_ms_frame`` / ``latency_ms_batch32``: median wall time of the student's forward pass
  on 1 and on 32 frames at ``size``² (all of its inputs on one machine), after warm-up.
- ``drone_ms_frame``: the aerial robot's own share, its RGB encoder on one frame (it runs on the
  drone, in parallel with the ground robot); ``ego_ms_frame`` = the rest (ground encoder, fusion,
  decoder), what the ground robot computes itself.
- ``package_bytes``: the serialised feature map (:mod:`caml_seg.core.comm`) one robot sends the other
  per frame, float32; ``package_bytes_fp16`` the same in float16. 0 for single-robot variants;
  None for an integer message (``message_bits``), which is its own package.
- ``message_bytes``: the exact bytes of the drone's message per frame, as sent: the float32 values,
  or the packed codes with their scale and offset (:func:`caml_seg.core.comm.pack_message` of what the
  model's drone half returned); ``message_bytes_224`` the same setting's bytes at 224²
  (:func:`caml_seg.core.comm.message_bytes`). ``codec``: the students' ``message_channels`` and
  ``message_bits`` (two-robot variants; none by default, the paper's uncompressed map).
- ``train_frames_per_s``: optimisation steps of the deployed stage (with the teacher's forward
  pass for distillation, as in training) on tensors already in memory.
- ``gflops_frame``: forward FLOPs for one frame, counted by ``torch.utils.flop_counter``.

The main rows compute in the precision training uses by default (``amp``: bf16 autocast on a CPU
with AVX-512 BF16/AMX or a GPU with bf16; :mod:`caml_seg.core.precision`). ``compare_precision`` adds
rows per variant and input size with the training throughput and the evaluation latency in fp32
and under autocast, measured alternately in the same run. ``train_end_to_end`` times whole
``caml-seg train`` runs with ``amp=true`` against ``amp=false`` on the same data and seed.
"""

from __future__ import annotations

import copy
import functools
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence

import torch

from caml_seg.core import precision
from caml_seg.core.comm import encode_feature_map, message_bytes, pack_message, stride32_side
from caml_seg.models import VARIANTS, build_model, count_params
from caml_seg.models.losses import cross_entropy, kd_loss

BENCH_CLASSES = 12


def codec_args(variant: str, codec: dict | None) -> dict:
    """``codec`` (``message_channels``, ``message_bits``) for a student that fuses the drone's RGB, else {}."""
    return {k: v for k, v in (codec or {}).items() if v is not None} if ("aerial", "rgb") in VARIANTS[variant]["student"] else {}


@functools.cache
def _built(variant: str, stage: str, codec: tuple):
    return build_model(variant, stage, BENCH_CLASSES, **dict(codec))


def bench_model(variant: str, stage: str = "student", codec: dict | None = None):
    """A new model of ``variant``'s ``stage`` as the bench measures it (random weights; a student
    with ``codec``): a copy of the one built the first time in this process. A bench times each
    model in up to six settings (the main row, fp32 and amp, training and evaluation), and building
    smp's encoders again costs 0.2–0.8 s a model on a CPU, copying one a tenth of that.
    :func:`run_bench` lets go of the built models when it returns."""
    kw = codec_args(variant, codec) if stage == "student" else {}
    return copy.deepcopy(_built(variant, stage, tuple(sorted(kw.items()))))


def bench_student(variant: str, codec: dict | None = None):
    """The student of ``variant`` as the bench measures it (random weights), with ``codec``,
    built now: its weights follow torch's seed."""
    return build_model(variant, "student", BENCH_CLASSES, **codec_args(variant, codec))


def wire_bytes(model, sent) -> bytes:
    """The bytes one frame's message (``model.drone_message``'s output, batch 1) takes on the radio."""
    if isinstance(sent, tuple):
        codes, scale, offset = (t.detach().cpu() for t in sent)
        return pack_message(codes[0].numpy(), float(scale[0]), float(offset[0]), model.codec.bits)
    return sent[0].detach().cpu().float().numpy().astype("<f4").tobytes()


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    return f"cpu: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads"


def make_batch(model, batch: int, size: int, device: torch.device, generator: torch.Generator):
    """Random inputs with every input of ``model`` present, and a random label map."""
    inputs, present = {}, {}
    for role, modality in model.inputs:
        c = 3 if modality == "rgb" else 1
        x = torch.randn(batch, c, size, size, generator=generator)
        if modality == "depth":
            x = x.abs() * 3.0
        inputs.setdefault(role, {})[modality] = x.to(device)
        present.setdefault(role, {})[modality] = torch.ones(batch, dtype=torch.bool, device=device)
    label = torch.randint(0, model.num_classes, (batch, size, size), generator=generator).to(device)
    return inputs, present, label


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn: Callable[[], object], device: torch.device, repeats: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times)


def drone_share_ms(model, encoder, batch, device: torch.device, repeats: int) -> float:
    """Median time the aerial encoder takes inside full forward passes (timed by hooks, so the
    drone's and the ground robot's shares come from the same calls)."""
    spans: list[float] = []
    start: list[float] = []

    def pre(_module, _args):
        _sync(device)
        start.append(time.perf_counter())

    def post(_module, _args, _out):
        _sync(device)
        spans.append((time.perf_counter() - start.pop()) * 1000.0)

    handles = [encoder.register_forward_pre_hook(pre), encoder.register_forward_hook(post)]
    try:
        for _ in range(repeats + 1):
            model(batch[0], batch[1])
    finally:
        for h in handles:
            h.remove()
    return statistics.median(spans[1:])


def forward_flops(model, inputs, present) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(inputs, present)
    return int(counter.get_total_flops())


def _channels_last(tree, on: bool):
    if not on:
        return tree
    return {r: {m: x.contiguous(memory_format=torch.channels_last) for m, x in d.items()} for r, d in tree.items()}


def train_step(variant: str, size: int, batch: int, device: torch.device, generator: torch.Generator,
               dtype=None, codec: dict | None = None) -> Callable[[], None]:
    """One optimisation step of the deployed stage (distillation included where it applies),
    computed as ``caml-seg train`` computes it in ``dtype`` (None: fp32): autocast forward passes,
    fp32 losses, channels_last where :func:`caml_seg.core.precision.use_channels_last` says so."""
    cl = precision.use_channels_last(device, True, dtype)
    fmt = torch.channels_last if cl else torch.contiguous_format
    student = bench_model(variant, "student", codec).to(device, memory_format=fmt).train()
    teacher = None
    if VARIANTS[variant]["teacher"] is not None:
        teacher = bench_model(variant, "teacher").to(device, memory_format=fmt).eval()
    model_for_inputs = teacher or student
    inputs, present, label = make_batch(model_for_inputs, batch, size, device, generator)
    inputs = _channels_last(inputs, cl)
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)

    def step():
        with precision.autocast(device, dtype):
            logits = student(inputs, present)
            if teacher is not None:
                with torch.no_grad():
                    t_logits = teacher(inputs, present)
        if teacher is not None:
            loss = kd_loss(logits.float(), t_logits.float(), label)
        else:
            loss = cross_entropy(logits.float(), label)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def train_throughput(variant: str, size: int, batch: int, steps: int, device: torch.device,
                     generator: torch.Generator, dtype=None, codec: dict | None = None) -> float:
    """Frames/s of :func:`train_step` in ``dtype`` (median of ``steps`` steps after one warm-up)."""
    ms = median_ms(train_step(variant, size, batch, device, generator, dtype, codec), device, repeats=steps, warmup=1)
    return batch / (ms / 1000.0)


def interleaved_ms(fns: dict[str, Callable[[], object]], device: torch.device, repeats: int,
                   warmup: int = 1) -> dict[str, float]:
    """Median ms of each of ``fns``, timed in alternation (a, b, a, b, ...), so that a change in the
    machine's load during the measurement hits every one of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    _sync(device)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            _sync(device)
            times[k].append((time.perf_counter() - t0) * 1000.0)
    return {k: statistics.median(v) for k, v in times.items()}


def eval_latency_ms(variant: str, size: int, batch: int, repeats: int, device: torch.device,
                    generator: torch.Generator, dtype=None, codec: dict | None = None) -> float:
    """Median ms of the deployed student's forward pass on ``batch`` frames in ``dtype``."""
    cl = precision.use_channels_last(device, True, dtype)
    model = bench_model(variant, "student", codec).to(device).eval()
    if cl:
        model = model.to(memory_format=torch.channels_last)
    inputs, present, _ = make_batch(model, batch, size, device, generator)
    inputs = _channels_last(inputs, cl)
    with torch.inference_mode(), precision.autocast(device, dtype):
        return median_ms(lambda: model(inputs, present), device, repeats, warmup=2)


def compare_precision(variants: Sequence[str], sizes: Sequence[int], device: torch.device, train_batch: int,
                      train_steps: int, repeats: int, progress: Callable[[str], None] | None = None,
                      codec: dict | None = None) -> list[dict]:
    """Per variant and size: training frames/s and evaluation latency (1 frame) in fp32 and in the
    autocast dtype. The two training steps are timed in alternation (fp32, mixed, fp32, ...) and the
    two latencies back to back, so that the machine's load hits both precisions alike."""
    dtype = precision.autocast_dtype(device, True)
    rows = []
    for size in sizes:
        for v in variants:
            if progress:
                progress(f"{v} at {size}², fp32 vs {precision.describe(dtype)}")
            g = torch.Generator().manual_seed(0)
            steps = {p: train_step(v, size, train_batch, device, g, d, codec) for p, d in (("fp32", None), ("amp", dtype))}
            tp = {p: train_batch / (ms / 1000.0) for p, ms in interleaved_ms(steps, device, train_steps).items()}
            del steps
            lat = {p: eval_latency_ms(v, size, 1, repeats, device, g, d, codec) for p, d in (("fp32", None), ("amp", dtype))}
            rows.append({"variant": v, "size": size, "amp_dtype": precision.describe(dtype), "train_batch": train_batch,
                         "train_frames_per_s_fp32": tp["fp32"], "train_frames_per_s_amp": tp["amp"],
                         "train_speedup": tp["amp"] / tp["fp32"],
                         "eval_ms_frame_fp32": lat["fp32"], "eval_ms_frame_amp": lat["amp"],
                         "eval_speedup": lat["fp32"] / lat["amp"]})
    return rows


def precision_table(rows: list[dict]) -> str:
    dt = rows[0]["amp_dtype"] if rows else "amp"
    lines = [f"| variant | input | train frames/s fp32 | train frames/s {dt} | × | eval ms/frame fp32 "
             f"| eval ms/frame {dt} | × |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['size']}² | {r['train_frames_per_s_fp32']:.1f} "
                     f"| {r['train_frames_per_s_amp']:.1f} | **{r['train_speedup']:.2f}** "
                     f"| {r['eval_ms_frame_fp32']:.1f} | {r['eval_ms_frame_amp']:.1f} | {r['eval_speedup']:.2f} |")
    return "\n".join(lines) + "\n"


def train_end_to_end(variant: str, size: int, data: str | None, overrides: Sequence[str] = (),
                     rounds: int = 1, progress: Callable[[str], None] | None = None) -> dict:
    """Wall time of whole ``caml-seg train`` runs (fresh processes: start-up, data cache, both
    stages, checkpoints and the final evaluation) with ``amp=false`` and ``amp=true``, alternated
    ``rounds`` times on the same data, seed and settings; the speed-up is fp32 time / amp time."""
    times: dict[str, list[float]] = {"false": [], "true": []}
    base = [sys.executable, "-m", "caml_seg", "train", "--variant", variant, *(["--data", str(data)] if data else [])]
    with tempfile.TemporaryDirectory(prefix="caml-bench-") as tmp:
        for r in range(rounds):
            for amp in ("false", "true"):
                if progress:
                    progress(f"caml-seg train --variant {variant} size={size} amp={amp} (round {r + 1}/{rounds})")
                out = os.path.join(tmp, f"{amp}-{r}")
                t0 = time.perf_counter()
                proc = subprocess.run([*base, "--out", out, f"size={size}", "progress=false", *overrides, f"amp={amp}"],
                                      capture_output=True, text=True)
                times[amp].append(time.perf_counter() - t0)
                if proc.returncode != 0:
                    raise RuntimeError(f"caml-seg train amp={amp} failed:\n{proc.stderr[-2000:]}")
    fp32, amp = statistics.median(times["false"]), statistics.median(times["true"])
    return {"variant": variant, "size": size, "overrides": list(overrides), "rounds": rounds,
            "seconds_fp32": times["false"], "seconds_amp": times["true"], "speedup": fp32 / amp}


def bench_variant(variant: str, size: int, device: torch.device, repeats: int, train_batch: int,
                  train_steps: int, seed: int = 0, dtype=None, codec: dict | None = None) -> dict:
    g = torch.Generator().manual_seed(seed)
    model = bench_model(variant, "student", codec).to(device).eval()
    teacher_params = None
    if VARIANTS[variant]["teacher"] is not None:
        teacher_params = count_params(_built(variant, "teacher", ()))
    one = make_batch(model, 1, size, device, g)
    many = make_batch(model, 32, size, device, g)
    flops = forward_flops(model, one[0], one[1])
    cl = precision.use_channels_last(device, True, dtype)
    if cl:
        model = model.to(memory_format=torch.channels_last)
        one = (_channels_last(one[0], True), *one[1:])
        many = (_channels_last(many[0], True), *many[1:])
    drone_ms, package, package16, sent_bytes, bytes_224 = 0.0, 0, 0, 0, 0
    with torch.inference_mode():
        with precision.autocast(device, dtype):
            lat1 = median_ms(lambda: model(one[0], one[1]), device, repeats, warmup=2)
            lat32 = median_ms(lambda: model(many[0], many[1]), device, max(2, repeats // 3))
            if "aerial" in one[0]:
                drone_ms = drone_share_ms(model, model.encoders["aerial_rgb"], one, device, repeats)
        if "aerial" in one[0]:
            sent = model.drone_message(one[0]["aerial"]["rgb"])  # what the drone's half sends, fp32
            sent_bytes = len(wire_bytes(model, sent))
            values = sent[0] if isinstance(sent, tuple) else sent
            side = stride32_side(224)
            bytes_224 = message_bytes(values.shape[1], side, side, model.codec.bits if model.codec else None)
            if isinstance(sent, tuple):
                package = package16 = None
            else:
                package = len(encode_feature_map(values[0], "float32"))
                package16 = len(encode_feature_map(values[0], "float16"))
    return {
        "variant": variant,
        "params": count_params(model),
        "teacher_params": teacher_params,
        "gflops_frame": flops / 1e9,
        "latency_ms_frame": lat1,
        "latency_ms_batch32": lat32,
        "ego_ms_frame": max(lat1 - drone_ms, 0.0),
        "drone_ms_frame": drone_ms,
        "package_bytes": package,
        "package_bytes_fp16": package16,
        "message_bytes": sent_bytes,
        "message_bytes_224": bytes_224,
        "codec": codec_args(variant, codec) or None,
        "train_frames_per_s": train_throughput(variant, size, train_batch, train_steps, device, g, dtype, codec),
        "train_batch": train_batch,
    }


def run_bench(variants: Sequence[str] = tuple(VARIANTS), *, size: int, device: str,
              repeats: int, train_batch: int | None = None, train_steps: int,
              progress: Callable[[str], None] | None = None, amp: bool = True,
              compare_sizes: Sequence[int] = (), codec: dict | None = None) -> dict:
    """The main rows at ``size`` in the precision ``amp`` gives; with ``compare_sizes``, also
    :func:`compare_precision`'s rows at those sizes."""
    from caml_seg.core.device import select_device

    dev = select_device(device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    dtype = precision.autocast_dtype(dev, amp)
    batch = train_batch or (32 if dev.type == "cuda" else 8)
    rows = []
    try:
        for v in variants:
            if progress:
                progress(v)
            rows.append(bench_variant(v, size, dev, repeats, batch, train_steps, dtype=dtype, codec=codec))
        out = {"device": device_name(dev), "size": [size, size], "torch": torch.__version__,
               "precision": precision.describe(dtype),
               "codec": {k: v for k, v in (codec or {}).items() if v is not None} or None, "rows": rows}
        if compare_sizes:
            out["precision_rows"] = compare_precision(variants, compare_sizes, dev, batch, train_steps, repeats,
                                                      progress, codec)
    finally:
        _built.cache_clear()  # the models bench_model copied from
    return out


def _kb(n) -> str:
    return "–" if n is None else f"{n / 1000:.1f}"


def _codec_text(codec: dict) -> str:
    parts = []
    if codec.get("message_channels") is not None:
        parts.append(f"message_channels={codec['message_channels']}")
    if codec.get("message_bits") is not None:
        parts.append(f"message_bits={codec['message_bits']}")
    return " ".join(parts)


def markdown_table(result: dict) -> str:
    fcn = next((r for r in result["rows"] if r["variant"] == "fcn"), None)
    lines = [
        f"Device: {result['device']} · input {result['size'][0]}×{result['size'][1]} · torch {result['torch']} "
        f"· {result.get('precision', 'fp32')}" + (f" · message {_codec_text(result['codec'])}" if result.get("codec") else ""),
        "",
        "| variant | student params | teacher params | GFLOPs/frame | latency/frame (ms) | × FCN | latency/batch 32 (ms) "
        "| ego ms/frame | drone ms/frame | package fp32 (KB) | package fp16 (KB) | message (bytes) "
        "| message at 224² (bytes) | train frames/s (batch) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        ratio = f"{r['latency_ms_frame'] / fcn['latency_ms_frame']:.2f}" if fcn else "–"
        tp = f"{r['teacher_params'] / 1e6:.2f} M" if r["teacher_params"] else "–"
        lines.append(
            f"| {r['variant']} | {r['params'] / 1e6:.2f} M | {tp} | {r['gflops_frame']:.2f} | {r['latency_ms_frame']:.1f} "
            f"| {ratio} | {r['latency_ms_batch32']:.0f} | {r['ego_ms_frame']:.1f} | {r['drone_ms_frame']:.1f} "
            f"| {_kb(r['package_bytes'])} | {_kb(r['package_bytes_fp16'])} | {r['message_bytes']:,} "
            f"| {r['message_bytes_224']:,} | {r['train_frames_per_s']:.1f} ({r['train_batch']}) |"
        )
    text = "\n".join(lines) + "\n"
    if result.get("precision_rows"):
        text += ("\nfp32 against mixed precision, each pair measured back to back (training: the deployed "
                 f"stage's step, batch {result['precision_rows'][0]['train_batch']}; evaluation: one frame):\n\n"
                 + precision_table(result["precision_rows"]))
    return text
