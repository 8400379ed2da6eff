"""``caml-seg bench``: what each deployed student costs — parameters, FLOPs, latency, bytes sent.

All rows are measured in one run on one device, so ratios between variants are meaningful. The
models are built as ``--preset paper`` builds them (the stride-32 ``fcn32s`` head, 224²):

- ``latency_ms_frame`` / ``latency_ms_batch32``: median wall time of the student's forward pass
  on 1 and on 32 frames at ``size``² (all of its inputs on one machine), after warm-up.
- ``drone_ms_frame``: the aerial robot's own share, its RGB encoder on one frame (it runs on the
  drone, in parallel with the ground robot); ``ego_ms_frame`` = the rest (ground encoder, fusion,
  decoder), what the ground robot computes itself.
- ``package_bytes``: the serialised feature map (:mod:`caml_seg.comm`) one robot sends the other
  per frame, float32; ``package_bytes_fp16`` the same in float16. 0 for single-robot variants.
- ``train_frames_per_s``: optimisation steps of the deployed stage (with the teacher's forward
  pass for distillation, as in training) on tensors already in memory.
- ``gflops_frame``: forward FLOPs for one frame, counted by ``torch.utils.flop_counter``.
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable, Sequence

import torch

from caml_seg.comm import encode_feature_map
from caml_seg.losses import cross_entropy, kd_loss
from caml_seg.models import VARIANTS, build_model, count_params

BENCH_CLASSES = 12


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


def train_throughput(variant: str, size: int, batch: int, steps: int, device: torch.device,
                     generator: torch.Generator) -> float:
    """Frames/s of the deployed stage's optimisation step (distillation included where it applies)."""
    student = build_model(variant, "student", BENCH_CLASSES).to(device).train()
    teacher = None
    if VARIANTS[variant]["teacher"] is not None:
        teacher = build_model(variant, "teacher", BENCH_CLASSES).to(device).eval()
    model_for_inputs = teacher or student
    inputs, present, label = make_batch(model_for_inputs, batch, size, device, generator)
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)
    use_amp = device.type == "cuda"

    def step():
        with torch.autocast(device.type, enabled=use_amp):
            if teacher is not None:
                with torch.no_grad():
                    t_logits = teacher(inputs, present)
                loss = kd_loss(student(inputs, present), t_logits, label)
            else:
                loss = cross_entropy(student(inputs, present), label)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    ms = median_ms(step, device, repeats=steps, warmup=1)
    return batch / (ms / 1000.0)


def bench_variant(variant: str, size: int, device: torch.device, repeats: int, train_batch: int,
                  train_steps: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    model = build_model(variant, "student", BENCH_CLASSES).to(device).eval()
    teacher_params = None
    if VARIANTS[variant]["teacher"] is not None:
        teacher_params = count_params(build_model(variant, "teacher", BENCH_CLASSES))
    one = make_batch(model, 1, size, device, g)
    many = make_batch(model, 32, size, device, g)
    drone_ms, package, package16 = 0.0, 0, 0
    with torch.inference_mode():
        lat1 = median_ms(lambda: model(one[0], one[1]), device, repeats, warmup=2)
        lat32 = median_ms(lambda: model(many[0], many[1]), device, max(2, repeats // 3))
        if "aerial" in one[0]:
            enc = model.encoders["aerial_rgb"]
            drone_ms = drone_share_ms(model, enc, one, device, repeats)
            fmap = enc(one[0]["aerial"]["rgb"])["c5"][0]
            package = len(encode_feature_map(fmap, "float32"))
            package16 = len(encode_feature_map(fmap, "float16"))
    return {
        "variant": variant,
        "params": count_params(model),
        "teacher_params": teacher_params,
        "gflops_frame": forward_flops(model, one[0], one[1]) / 1e9,
        "latency_ms_frame": lat1,
        "latency_ms_batch32": lat32,
        "ego_ms_frame": max(lat1 - drone_ms, 0.0),
        "drone_ms_frame": drone_ms,
        "package_bytes": package,
        "package_bytes_fp16": package16,
        "train_frames_per_s": train_throughput(variant, size, train_batch, train_steps, device, g),
        "train_batch": train_batch,
    }


def run_bench(variants: Sequence[str] = tuple(VARIANTS), size: int = 224, device: str = "auto",
              repeats: int = 9, train_batch: int | None = None, train_steps: int = 3,
              progress: Callable[[str], None] | None = None) -> dict:
    from caml_seg.train import select_device

    dev = select_device(device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True
    batch = train_batch or (32 if dev.type == "cuda" else 8)
    rows = []
    for v in variants:
        if progress:
            progress(v)
        rows.append(bench_variant(v, size, dev, repeats, batch, train_steps))
    return {"device": device_name(dev), "size": [size, size], "torch": torch.__version__, "rows": rows}


def markdown_table(result: dict) -> str:
    fcn = next((r for r in result["rows"] if r["variant"] == "fcn"), None)
    lines = [
        f"Device: {result['device']} · input {result['size'][0]}×{result['size'][1]} · torch {result['torch']}",
        "",
        "| variant | student params | teacher params | GFLOPs/frame | latency/frame (ms) | × FCN | latency/batch 32 (ms) "
        "| ego ms/frame | drone ms/frame | package fp32 (KB) | package fp16 (KB) | train frames/s (batch) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        ratio = f"{r['latency_ms_frame'] / fcn['latency_ms_frame']:.2f}" if fcn else "–"
        tp = f"{r['teacher_params'] / 1e6:.2f} M" if r["teacher_params"] else "–"
        lines.append(
            f"| {r['variant']} | {r['params'] / 1e6:.2f} M | {tp} | {r['gflops_frame']:.2f} | {r['latency_ms_frame']:.1f} "
            f"| {ratio} | {r['latency_ms_batch32']:.0f} | {r['ego_ms_frame']:.1f} | {r['drone_ms_frame']:.1f} "
            f"| {r['package_bytes'] / 1000:.1f} | {r['package_bytes_fp16'] / 1000:.1f} "
            f"| {r['train_frames_per_s']:.1f} ({r['train_batch']}) |"
        )
    return "\n".join(lines) + "\n"
