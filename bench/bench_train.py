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

``--loop DATA`` times the training loop itself instead (:func:`loop`): :func:`hloc_rendernet.train.main` on a
dataset of the synthetic generator's layout (DATA/scannet for pretraining, DATA's database for fine-tuning), the
first epoch of each stage, with the real frames, renders and teachers, in three settings per round, interleaved:
without the teacher cache (``cache.teacher: false``, the frames computed in memory), with an empty one (cold:
the first run) and with the one that run filled (warm: a second run). It reports, in wall and in CPU seconds (one
thread: CPU seconds move less than wall seconds when other jobs share the machine), the first epoch's steps / s
(from its first batch to the end of its last step: the batches, the steps and the checkpoint between them), each
stage's time (its setup and the global teacher's fit, the epoch, its validation and checkpoints) and the time
spent getting frames (computed or loaded), and whether the three settings trained the same parameters (they must,
bit for bit). ``--repeats`` counts how often a training pair (target, sources) repeats over a stage's steps
(:func:`pair_repeats`).

    python -m bench.bench_train --loop DATA [--conf confs/train_cpu.yaml] [--rounds 2] [--stages pretrain finetune]
        [--work DIR] [--threads T] [--repeats] [--json FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hloc_rendernet import provenance, train, train_data
from hloc_rendernet.teachers import get_model
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from hloc_rendernet.teachers.xfeat import network_size

PAPER_CONF = Path(__file__).resolve().parents[1] / "confs" / "train_paper.yaml"
CPU_CONF = PAPER_CONF.with_name("train_cpu.yaml")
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


# ---------------------------------------------------------------------------------------------
# The training loop on a dataset, with and without the teacher cache


def dataset_conf(data: Path, conf_path: Path = CPU_CONF, stages=("pretrain", "finetune"), work: Path | None = None,
                 one_epoch: bool = True) -> dict:
    """The training conf of ``conf_path`` on the dataset ``data`` (DATA/scannet, DATA's database) for ``stages``,
    (one_epoch: the first epoch of each), no progress bar; the cutout poses cached in ``work``/poses."""
    conf = train.load_conf(conf_path)
    data = Path(data)
    conf["data"].update(scannet_dir=str(data / "scannet") if "pretrain" in stages else None, synthetic=None)
    conf["finetune"]["dataset_dir"] = str(data) if "finetune" in stages else None
    if work is not None:
        conf["finetune"]["pose_cache_dir"] = str(Path(work) / "poses")
    conf["train"]["progress"] = False
    if one_epoch:
        conf["train"]["epochs"] = conf["finetune"]["epochs"] = 1
    return conf


def pair_repeats(conf: dict) -> dict:
    """{stage: counts} of the training pairs over all the conf's steps of each stage: ``pairs``, ``exact_repeats``
    (a (target, sources) pair drawn before, sources in the same order: a render that could be reused bit for bit),
    ``set_repeats`` (the same sources in any order), ``source_sets`` (how many source sets the targets have),
    ``val_pairs`` and ``val_renders`` (the fixed validation pairs are rendered at every epoch's end)."""
    import math
    conf = train.load_conf(conf)
    conf["cache"]["teacher"] = False
    lconf = {**conf["teachers"]["local"], "dense": True, "normalize_dense": False}
    teacher = get_model(lconf["name"])(lconf).eval()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for stage, on in (("pretrain", conf["data"]["scannet_dir"]), ("finetune", conf["finetune"]["dataset_dir"])):
            if not on:
                continue
            sc = train._stage_conf(conf, stage)
            _, cand, tt, vt = train._stage_pairs(stage, conf, Path(tmp) / stage, sc, teacher, torch.device("cpu"))
            B, sid = int(sc["batch_size"]), train.STAGES[stage]
            spe = max(1, math.ceil(int(sc["pairs_per_epoch"]) / B))
            pairs = []
            for step in range(int(sc["epochs"]) * spe):
                tg, ss = train.batch_pairs(int(conf["seed"]), sid, *divmod(step, spe), B, spe, tt, cand["train"],
                                           sc["num_sources"])
                pairs += [(t, tuple(s)) for t, s in zip(tg, ss)]
            val = min(len(vt), int(conf["train"]["val_pairs"]))
            out[stage] = {"pairs": len(pairs), "exact_repeats": len(pairs) - len(Counter(pairs)),
                          "set_repeats": len(pairs) - len(Counter((t, frozenset(s)) for t, s in pairs)),
                          "targets": len(tt), "source_sets": sum(math.comb(len(cand["train"][int(t)]), min(
                              int(sc["num_sources"]), len(cand["train"][int(t)]))) for t in tt),
                          "val_pairs": val, "val_renders": val * int(sc["epochs"]), "epochs": int(sc["epochs"])}
    return out


def _params_sha(path: Path) -> str:
    """sha256 of a checkpoint's model tensors (names, dtypes, shapes, bytes)."""
    h = hashlib.sha256()
    for k, v in sorted(torch.load(path, weights_only=True)["model"].items()):
        v = v.contiguous()
        h.update(f"{k}:{v.dtype}:{tuple(v.shape)};".encode() + v.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class _Timers:
    """Wall and CPU seconds spent in FrameSet.frame_arrays (getting frames), make_batch and train_step while
    installed, and the span of a stage's training steps: from its first make_batch (the loop's first batch: the
    validation's come after the last step of an epoch) to the end of its last train_step."""

    KEYS = ("frames", "make_batch", "train_step")

    def __init__(self):
        self.reset()

    def reset(self):
        self.s = {f"{k}_{c}": 0.0 for k in self.KEYS for c in ("s", "cpu_s")}
        self.n = {"frames": 0, "steps": 0}
        self.start = self.end = None

    def wrap(self, owner, name: str, key: str):
        fn = getattr(owner, name)

        def timed(*args, **kwargs):
            t, c = time.perf_counter(), time.process_time()
            if key == "make_batch" and self.start is None:
                self.start = (t, c)
            try:
                return fn(*args, **kwargs)
            finally:
                t2, c2 = time.perf_counter(), time.process_time()
                self.s[f"{key}_s"] += t2 - t
                self.s[f"{key}_cpu_s"] += c2 - c
                if key == "frames":
                    self.n["frames"] += 1
                if key == "train_step":
                    self.n["steps"] += 1
                    self.end = (t2, c2)
        setattr(owner, name, timed)
        return fn


SETTINGS = ("no cache", "cold", "warm")


def loop(data: Path, conf_path: Path = CPU_CONF, rounds: int = 2, stages=("pretrain", "finetune"),
         work: Path | None = None, threads: int | None = None, repeats: bool = False,
         json_path: Path | None = None) -> dict:
    """Time the first epoch of each stage of ``train.main`` on ``data`` in the three :data:`SETTINGS`, ``rounds``
    times interleaved; returns (and writes to json_path) the rows, the ratios to "no cache" within each round and,
    with ``repeats``, :func:`pair_repeats` of the conf (all its epochs)."""
    report = provenance.report_record(json_path, "bench_train")
    if threads:
        torch.set_num_threads(int(threads))
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="bench_train-")) if own else Path(work)
    work.mkdir(parents=True, exist_ok=True)
    conf = dataset_conf(data, conf_path, stages, work)
    if conf["finetune"]["dataset_dir"]:
        train._inloc_frames(conf, work)  # the cutout poses, recovered once before anything is timed
    rows = []
    try:
        rep = pair_repeats(dataset_conf(data, conf_path, stages, work, one_epoch=False)) if repeats else None
        warm_up = json.loads(json.dumps(conf))  # one untimed step of each stage first (imports, allocator, files)
        warm_up["train"]["max_steps"], warm_up["cache"]["teacher"] = 1, False
        train.main(warm_up, work / "warm-up")
        shutil.rmtree(work / "warm-up")
        for r in range(rounds):
            cache = work / f"cache-{r}"
            shutil.rmtree(cache, ignore_errors=True)
            for setting in SETTINGS:
                c = json.loads(json.dumps(conf))
                c["cache"].update(teacher=setting != "no cache", dir=str(cache))
                out = work / f"run-{r}-{setting.replace(' ', '-')}"
                shutil.rmtree(out, ignore_errors=True)
                rows += _timed_run(c, out, r, setting)
                shutil.rmtree(out)
            shutil.rmtree(cache, ignore_errors=True)
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)
    ratios = []
    for r in range(rounds):
        for stage in stages:
            got = {row["setting"]: row for row in rows if row["round"] == r and row["stage"] == stage}
            base = got["no cache"]
            for setting in SETTINGS[1:]:
                ratios.append({"round": r, "stage": stage, "setting": setting,
                               **{k: got[setting][k] / base[k] for k in ("steps_per_s", "steps_per_cpu_s", "stage_s",
                                                                         "stage_cpu_s")},
                               "same_parameters": got[setting]["params_sha256"] == base["params_sha256"]})
    result = {"data": str(data), "conf": str(conf_path), "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
              "torch": torch.__version__, "rows": rows, "ratios": ratios,
              "repeats": rep}
    print(loop_table(result))
    if json_path is not None:
        provenance.write_text(Path(json_path), json.dumps(result, indent=1), report)
    return result


def _timed_run(conf: dict, out: Path, r: int, setting: str) -> list[dict]:
    timers = _Timers()
    originals = {"frame_arrays": timers.wrap(train_data.FrameSet, "frame_arrays", "frames"),
                 "make_batch": timers.wrap(train, "make_batch", "make_batch"),
                 "train_step": timers.wrap(train, "train_step", "train_step")}
    train_stage = train.train_stage
    stages = {}

    def staged(stage, *args, **kwargs):
        timers.reset()
        t, c = time.perf_counter(), time.process_time()
        try:
            return train_stage(stage, *args, **kwargs)
        finally:
            (t0, c0), (t1, c1) = timers.start, timers.end
            stages[stage] = {"stage_s": time.perf_counter() - t, "stage_cpu_s": time.process_time() - c,
                             "steps": timers.n["steps"], "loop_s": t1 - t0, "loop_cpu_s": c1 - c0,
                             "steps_per_s": timers.n["steps"] / (t1 - t0),
                             "steps_per_cpu_s": timers.n["steps"] / (c1 - c0), **timers.s,
                             "frames": timers.n["frames"]}
    train.train_stage = staged
    try:
        train.main(conf, out)
    finally:
        train.train_stage = train_stage
        train_data.FrameSet.frame_arrays = originals["frame_arrays"]
        train.make_batch, train.train_step = originals["make_batch"], originals["train_step"]
    rows = []
    for stage, row in stages.items():
        epoch = json.loads((out / stage / train.LOG).read_text())["epochs"][0]
        rows.append({"round": r, "setting": setting, "stage": stage, **row, "epoch_s": epoch["seconds"],
                     "params_sha256": _params_sha(out / stage / train.CHECKPOINT)})
        print(f"round {r}, {setting}, {stage}: {row['steps_per_s']:.3f} steps/s ({row['steps_per_cpu_s']:.3f} per "
              f"CPU s) over the first epoch's {row['steps']} steps; stage {row['stage_s']:.1f} s "
              f"({row['stage_cpu_s']:.1f} CPU s), frames {row['frames_cpu_s']:.1f} CPU s", flush=True)
    return rows


def loop_table(result: dict) -> str:
    """A markdown table of :func:`loop`'s result: per stage and setting, the medians over the rounds (the ratios
    are to "no cache" within each round)."""
    def med(key, xs):
        return float(np.median([x[key] for x in xs])) if xs else float("nan")

    lines = ["| stage | setting | steps / s | x | steps / CPU s | x | stage CPU s | x | frames CPU s | "
             "same parameters |", "|---|---|---|---|---|---|---|---|---|---|"]
    rows, ratios = result["rows"], result["ratios"]
    for stage in dict.fromkeys(row["stage"] for row in rows):
        for setting in SETTINGS:
            mine = [row for row in rows if row["stage"] == stage and row["setting"] == setting]
            rat = [x for x in ratios if x["stage"] == stage and x["setting"] == setting]
            x = {k: f"{med(k, rat):.2f}" if rat else "" for k in ("steps_per_s", "steps_per_cpu_s", "stage_cpu_s")}
            same = ("yes" if all(x["same_parameters"] for x in rat) else "NO") if rat else ""
            lines.append(f"| {stage} | {setting} | {med('steps_per_s', mine):.3f} | {x['steps_per_s']} | "
                         f"{med('steps_per_cpu_s', mine):.3f} | {x['steps_per_cpu_s']} | "
                         f"{med('stage_cpu_s', mine):.1f} | {x['stage_cpu_s']} | {med('frames_cpu_s', mine):.1f} | "
                         f"{same} |")
    return "\n".join(lines)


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
    parser.add_argument("--loop", type=Path, metavar="DATA", help="time train.main's loop on this dataset instead, "
                        "without / with a cold / with a warm teacher cache (default conf: confs/train_cpu.yaml)")
    parser.add_argument("--rounds", type=int, default=2, help="--loop: interleaved rounds")
    parser.add_argument("--stages", nargs="+", default=["pretrain", "finetune"], choices=["pretrain", "finetune"])
    parser.add_argument("--work", type=Path, help="--loop: folder for the runs and caches (default: a temporary one)")
    parser.add_argument("--repeats", action="store_true", help="--loop: also count the repeated training pairs")
    args = parser.parse_args()
    if args.loop is not None:
        loop(args.loop, args.conf if args.conf != PAPER_CONF else CPU_CONF, args.rounds, tuple(args.stages),
             args.work, args.threads, args.repeats, args.json)
    else:
        main(args.conf, args.steps, args.warmup, args.batch_size, args.image_size, args.amp, args.device,
             args.threads, args.distinct, args.seed, args.json)
