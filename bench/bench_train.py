"""Training throughput of RenderNet distillation: steps / s and images / s of train.py's own step.

The model, heads, optimizer, GradScaler and loss are built as :func:`hloc_rendernet.train.train_stage` builds
them from a training conf (default ``confs/train_paper.yaml``: batch 24 at 640 x 480, the paper's cell loss,
AMP), and each step is :func:`hloc_rendernet.train.train_step`, the very function the training loop calls
(forward under autocast, scaled backward, optional clipping, Adam step; the losses read back as floats, as the
loop logs them). Only the batches are synthetic: ``--distinct`` seeded smooth random images go through the
frozen local teacher (XFeat, the conf's) for the target maps, F_p is a neighbour's map under a random coverage
mask (I_p the same under the same mask), the global teacher (the conf's kind) is fitted on those maps, and the
projected keypoints are random: every tensor has the shape and dtype :func:`train_data.make_batch` gives at
that size, so the network's cost is the real one; the render and the data loading (make_batch) are not timed.

``--warmup`` steps (cuDNN autotuning, allocator growth) are run first and not counted; then ``--steps`` steps
are timed (CUDA synchronised at both ends). ``--amp fp16`` (train.py's: float16 + GradScaler) is the default
on CUDA, ``bf16`` autocasts to bfloat16 (GradScaler off), ``off`` is float32; on CPU there is no AMP.

    python -m bench.bench_train [--conf confs/train_paper.yaml] [--steps 50] [--warmup 3] [--batch_size B]
        [--image_size W H] [--amp fp16|bf16|off] [--device cuda|cpu] [--threads T] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hloc_rendernet import provenance, train
from hloc_rendernet.teachers import get_model
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from hloc_rendernet.teachers.xfeat import network_size

PAPER_CONF = Path(__file__).resolve().parents[1] / "confs" / "train_paper.yaml"
AMP = {"fp16": torch.float16, "bf16": torch.bfloat16}


def smooth_images(num: int, height: int, width: int, seed: int) -> torch.Tensor:
    """(num, 3, H, W) seeded random images in [0, 1] with structure at several scales (not white noise, so the
    teacher's detections and maps look like an image's)."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(num, 3, height, width)
    for cell in (64, 16, 4):
        coarse = torch.rand(num, 3, max(height // cell, 1), max(width // cell, 1), generator=g)
        out += F.interpolate(coarse, (height, width), mode="bilinear", align_corners=False)
    return (out / 3).clamp(0, 1)


def coverage_masks(num: int, height: int, width: int, seed: int, coverage: float = 0.7) -> torch.Tensor:
    """(num, 1, H, W) float masks covering about ``coverage`` of the view in blobs, as a render's image_mask."""
    g = torch.Generator().manual_seed(seed + 1)
    coarse = torch.rand(num, 1, max(height // 32, 1), max(width // 32, 1), generator=g)
    smooth = F.interpolate(coarse, (height, width), mode="bilinear", align_corners=False)
    return (smooth < coverage).float()


@torch.no_grad()
def synthetic_batch(conf: dict, teacher, batch_size: int, image_size, distinct: int, seed: int, device):
    """(batch, global model, descriptor dim): a batch with :func:`train_data.make_batch`'s keys and shapes.

    image (B, 3, 8h, 8w), image_mask (B, 1, 8h, 8w), features (B, n, h, w), feature_mask (B, 1, h, w),
    target_dense (B, n, h, w), target_image (B, 3, 8h, 8w), target_global (B, m), kp (B, K, 2),
    kp_descriptors (B, n, K), kp_valid (B, K), kp_image_size (B, 2); (h, w) XFeat's grid of image_size (W, H).
    """
    W, H = int(image_size[0]), int(image_size[1])
    Hn, Wn = network_size(H, W)
    distinct = max(2, min(int(distinct), batch_size))
    images = smooth_images(distinct, Hn, Wn, seed).to(device)
    preds = [teacher({"image": images[i:i + 1]}) for i in range(distinct)]
    dense = torch.cat([p["dense_descriptors"] for p in preds]).float()  # (distinct, n, h, w)
    n, h, w = dense.shape[1:]
    # the global teacher, fitted on these maps (jittered copies: enough inputs for a full-rank whitening)
    gconf = {k: v for k, v in conf["teachers"]["global"].items() if k not in ("model_path", "fit_max_frames")}
    gm = GlobalModel(gconf)
    if gm.input_key == "dense_descriptors":
        inputs = [d.cpu().numpy() for d in dense]
    else:
        inputs = [p["descriptors"][0][:, p["scores"][0] > 0].float().cpu().numpy() for p in preds]
    rng = np.random.default_rng(seed)
    jittered = [x * (1 + 0.2 * rng.standard_normal(x.shape)).astype(np.float32) for x in inputs
                for _ in range(-(-(2 * n + 2) // len(inputs)))]
    gm.fit(jittered)
    gm.fitted_on = f"bench_train-seed{seed}"
    glob = torch.from_numpy(gm(inputs)).to(device)

    idx = torch.arange(batch_size) % distinct
    nbr = (idx + 1) % distinct  # F_p and I_p: a neighbouring image's, as if rendered from it
    image_mask = coverage_masks(batch_size, Hn, Wn, seed).to(device)
    feature_mask = F.max_pool2d(image_mask, 8)  # cells that received a point
    K = int(conf["loss"]["max_keypoints"])
    g = torch.Generator().manual_seed(seed + 2)
    kp = (torch.rand(batch_size, K, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])).to(device)
    batch = {"image": images[nbr] * image_mask, "image_mask": image_mask,
             "features": dense[nbr] * feature_mask, "feature_mask": feature_mask,
             "target_dense": dense[idx], "target_image": images[idx], "target_global": glob[idx].float(),
             "kp": kp, "kp_descriptors": F.normalize(torch.randn(batch_size, n, K, generator=g), dim=1).to(device),
             "kp_valid": torch.ones(batch_size, K, dtype=torch.bool, device=device),
             "kp_image_size": torch.tensor([[float(W), float(H)]] * batch_size, device=device)}
    return batch, gm, n


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(conf_path: Path = PAPER_CONF, steps: int = 50, warmup: int = 3, batch_size: int | None = None,
         image_size=None, amp: str = "fp16", device: str | None = None, threads: int | None = None,
         distinct: int = 8, seed: int = 0, json_path: Path | None = None) -> dict:
    """Time ``steps`` training steps (after ``warmup``); returns (and writes to json_path) steps_per_s,
    images_per_s, the per-step times and the setting."""
    report = provenance.report_record(json_path, "bench_train")  # a file not ours: refused before the work
    conf = train.load_conf(conf_path)
    if batch_size:
        conf["train"]["batch_size"] = int(batch_size)
    if image_size:
        conf["data"]["image_size"] = [int(image_size[0]), int(image_size[1])]
    if device:
        conf["train"]["device"] = device
    if threads:
        torch.set_num_threads(int(threads))
    if amp not in ("fp16", "bf16", "off"):
        raise ValueError(f"--amp must be fp16, bf16 or off, not {amp!r}")
    dev = train._device(conf)
    B, size = int(conf["train"]["batch_size"]), conf["data"]["image_size"]
    train.seed_everything(int(conf["seed"]))

    # as train.main / train_stage build them
    lconf = {**conf["teachers"]["local"], "dense": True, "normalize_dense": False}
    teacher = get_model(lconf["name"])(lconf).eval().to(dev)
    teacher.requires_grad_(False)
    batch, gm, n = synthetic_batch(conf, teacher, B, size, distinct, seed, dev)
    model = train.build_model(conf, teacher, gm, n)
    train.init_heads(conf, model, teacher, gm)
    model = model.to(dev).train()
    opt = torch.optim.Adam(train._trainable(model), lr=float(conf["train"]["lr"]),
                           weight_decay=float(conf["train"]["weight_decay"]))
    use_amp = amp != "off" and bool(conf["train"]["amp"]) and dev.type == "cuda"
    amp_dtype = AMP.get(amp, torch.float16)
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)

    def step() -> dict:
        losses = train.train_step(model, opt, scaler, batch, conf, use_amp, amp_dtype=amp_dtype)
        return {k: float(v.detach()) for k, v in losses.items()}  # read back each step, as the loop logs them

    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    for _ in range(warmup):
        step()
    sync(dev)
    times, losses = [], []
    start = time.perf_counter()
    for _ in range(steps):
        t = time.perf_counter()
        losses.append(step())
        times.append(time.perf_counter() - t)  # the float() reads synchronise each step
    sync(dev)
    wall = time.perf_counter() - start
    Hn, Wn = network_size(int(size[1]), int(size[0]))
    result = {
        "conf": str(conf_path), "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "torch": torch.__version__, "cuda": torch.version.cuda, "threads": torch.get_num_threads(),
        "batch_size": B, "image_size": [int(size[0]), int(size[1])], "network_size": [Wn, Hn],
        "amp": (amp if use_amp else "off"), "grad_scaler": scaler.is_enabled(), "warmup_steps": warmup,
        "steps": steps, "seconds": wall, "steps_per_s": steps / wall, "images_per_s": steps * B / wall,
        "step_s_median": float(np.median(times)), "step_s_min": float(np.min(times)),
        "trainable_parameters": sum(p.numel() for p in train._trainable(model)),
        "loss_first": losses[0]["total"] if losses else None, "loss_last": losses[-1]["total"] if losses else None,
        "losses_finite": bool(all(np.isfinite(v) for d in losses for v in d.values())),
        "loss_terms": sorted(losses[0]) if losses else [],
        "peak_memory_mb": torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None,
        "global_teacher": {"kind": gm.kind, "dim": gm.dim}, "batch": "synthetic (see bench_train's docstring)",
        "cpus": os.cpu_count(),
    }
    print(f"bench_train: {result['device']}, batch {B} at {size[0]} x {size[1]}, amp {result['amp']}: "
          f"{result['steps_per_s']:.3f} steps/s, {result['images_per_s']:.1f} images/s over {steps} steps "
          f"(median step {1000 * result['step_s_median']:.0f} ms)")
    if json_path is not None:
        provenance.write_text(Path(json_path), json.dumps(result, indent=1), report)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--conf", type=Path, default=PAPER_CONF, help="training conf (default confs/train_paper.yaml)")
    parser.add_argument("--steps", type=int, default=50, help="timed steps")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    parser.add_argument("--batch_size", type=int, help="default: the conf's train.batch_size")
    parser.add_argument("--image_size", type=int, nargs=2, metavar=("W", "H"), help="default: the conf's")
    parser.add_argument("--amp", default="fp16", choices=["fp16", "bf16", "off"],
                        help="on CUDA: fp16 (train.py's, with GradScaler), bf16, or off")
    parser.add_argument("--device", help="cuda or cpu (default: the conf's train.device, auto)")
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.add_argument("--distinct", type=int, default=8, help="distinct images in the synthetic batch")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the result here")
    args = parser.parse_args()
    main(args.conf, args.steps, args.warmup, args.batch_size, args.image_size, args.amp, args.device, args.threads,
         args.distinct, args.seed, args.json)
