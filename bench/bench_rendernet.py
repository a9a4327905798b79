"""Cost of a virtual view (render + RenderNet) beside the teacher, and peak memory of a virtual-database build.

Without ``--run`` (the default): **synthetic views only**, no files needed. Four cutouts of a generated floor
(``synthetic.build_floor``, the ``tiny`` preset's geometry) are ray-cast at each ``--sizes`` (default 512x384,
the ``benchmark`` preset's cutout size) with XFeat's dense map and keypoints, and a target 0.5 m off the scan
is rendered from them; the RenderNet is untrained with seeded weights. Render / RenderNet / sampling are timed
at each ``--threads`` (median over ``--reps``, one warm-up). With ``--against GITREF`` the same timings of the
renderer and RenderNet of that commit (``git archive`` of its ``hloc_rendernet`` into a temporary folder,
imported under another name) run interleaved with today's in one process, with the ratios and the largest
output differences:

    python -m bench.bench_rendernet [--sizes 512x384] [--threads 1] [--reps 15] [--against HEAD~3]

With ``--run DIR``: uses a generated ``benchmark`` run (dataset + the real database's hloc files) READ-ONLY: the
builds run on copies of features.h5 / global-feats.h5 / the fitted global model in ``--workdir`` (default
outputs/bench_rendernet, which also keeps the cutout poses recovered from XYZcut: about 2 minutes the first time).

1. **Per view**, at each ``--sizes`` (default 640x480 and the preset's cutout size) and each ``--threads``:
   seconds of ``render.render`` from ``--num_sources`` sources already loaded and prepared (their cached
   points, as in a build where the LRU cache holds them), of RenderNet's forward (both branches, with the
   input assembly of :func:`rendernet.network_inputs`) and of the descriptor sampling at the projected
   keypoints; beside it the teacher (XFeat, ``dense: True``, detection + descriptors, no I/O) on a real image
   of the same size, measured in the same run. At a size other than the cutouts', the sources are the cutouts
   resized to it (image bilinear, XYZ nearest, the teacher's dense map recomputed on the resized image), so
   that "640 x 480" means 640 x 480 sources and target. Median and min over ``--views`` seeded virtual views
   x ``--reps`` repetitions (one warm-up each).
2. **Peak memory** of ``python -m hloc_rendernet.build_virtual_db`` in a child process per run (``ru_maxrss``
   of that child from ``os.wait4``: the peak resident set of the whole process, torch included) at N and 4N
   views (a poses file of consecutive valid virtual views from a seeded start, validated here beforehand,
   built with ``--no_validate``). Streaming means the two peaks are about equal.
3. **Extrapolation** to an InLoc-scale build (``--inloc_views``, 5,556): seconds per view x views, on this
   CPU and, where ``torch.cuda.is_available()``, on the GPU.

The RenderNet is untrained by default (the cost does not depend on the weights), with the features file's
teachers so the build accepts it: ``global_dim`` = the fitted global model's dimension, target ``whitened``,
teachers ``{"local": "xfeat", "global": <kind>, "global_fitted_on": <its fitted_on>}``; ``--checkpoint`` uses
a trained one instead (it must match ``--global``, e.g. a gem-teacher checkpoint with ``--global gem``).

    python -m bench.bench_rendernet --run RUN [--global vlad] [--views 3]
        [--reps 5] [--threads 1 2] [--sizes 640x480 native] [--memory_views 16] [--build_threads T]
        [--workdir DIR] [--no_speed] [--no_memory]

Timings on a shared CPU are noisy: the load average is printed beside them; with another process busy on the
cores, 2 torch threads can be much slower than 1 (the threads wait for each other), so compare the rows of one
run only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from hloc_rendernet import filenames, provenance
from hloc_rendernet import virtual_sources
from hloc_rendernet import virtual_views as vv
from hloc_rendernet.build_virtual_db import default_conf as build_conf
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.extract_features import resize_image
from hloc_rendernet.geometry import scale_camera
from hloc_rendernet.io import list_h5_names
from hloc_rendernet.render import SourceView, render
from hloc_rendernet.rendernet import RenderNet, network_inputs, save_checkpoint
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from hloc_rendernet.teachers.xfeat import XFeat

FEATURES = "feats-xfeat-n4096-r640.h5"
INLOC_VIEWS = 5556
DEFAULT_THREADS = torch.get_num_threads()  # what a child process (the builds) gets
POSE_CACHE = "inloc-cutout-poses.json"


# ---------------------------------------------------------------------------------------------
# Helpers


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device):
    sync(device)
    t = time.perf_counter()
    out = fn()
    sync(device)
    return time.perf_counter() - t, out


def stats(ts) -> tuple[float, float]:
    return float(np.median(ts)), float(np.min(ts))


def fmt(ts) -> str:
    med, mn = stats(ts)
    return f"{1000 * med:.0f} / {1000 * mn:.0f}"


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def untrained_checkpoint(path: Path, gmodel: GlobalModel, seed: int) -> Path:
    """An untrained RenderNet whose teachers and dimensions match the database's files (see the docstring)."""
    torch.manual_seed(seed)
    model_conf = {"descriptor_dim": 64, "global_dim": int(gmodel.dim)}
    net = RenderNet(model_conf)
    teachers = {"local": "xfeat", "global": gmodel.kind, "global_fitted_on": gmodel.fitted_on}
    return save_checkpoint(path, net, {"model": model_conf, "global_target": "whitened"}, teachers,
                           extra={"note": "untrained, for bench_rendernet"})


def resized_source(src: SourceView, width: int, height: int, teacher: XFeat, device) -> tuple[SourceView, torch.Tensor]:
    """(the source as a real view of size width x height, that image (1, 3, H, W) for the teacher)."""
    if src.size == (width, height):
        return src, src.image[None]
    image = (src.image.permute(1, 2, 0).cpu().numpy() * 255).round().clip(0, 255).astype(np.uint8)
    image = resize_image(image, (width, height), "cv2_linear")
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float().to(device) / 255.0
    xyz = F.interpolate(src.xyz.permute(2, 0, 1)[None], (height, width), mode="nearest")[0].permute(1, 2, 0)
    with torch.no_grad():
        dense = teacher.dense_forward(x)[0][0]
    W0, H0 = src.size
    feats = {"dense_descriptors": dense, "keypoints": src.keypoints, "scores": src.scores,
             "descriptors": src.descriptors}
    view = SourceView.from_arrays(x[0], xyz, scale_camera(src.camera, width / W0, height / H0), src.cam_from_world,
                                  feats, features_image_size=(W0, H0), name=src.name, device=device)
    return view, x


def local_descriptors(net, pred: dict, rendered: dict, keypoints: torch.Tensor, size) -> torch.Tensor:
    """RenderNet_L's descriptors at the projected keypoints, as the build computes them."""
    fn = getattr(virtual_sources, "rendernet_local_descriptors", None)
    if fn is None:  # builds that sample RenderNet_L's map only
        return net.sampler(pred["dense_descriptors"], keypoints, size)[0]
    return fn(net, pred, rendered, keypoints, size, build_conf["local_descriptors"])


def pick_views(dataset, provider, rng, count: int, min_keypoints: int = 200) -> list[tuple[dict, list[str]]]:
    """``count`` seeded virtual views (of the sampled ones) that have sources, with their source names."""
    views = vv.sample_poses(dataset, None, vv.resolve_conf(None))
    picked = []
    for i in rng.permutation(len(views)):
        v = views[i]
        try:
            names = provider.choose(v)
        except ValueError:
            continue
        if len(names) < provider.conf["num_sources"]:
            continue
        picked.append((v, names))
        if len(picked) == count:
            break
    return picked


# ---------------------------------------------------------------------------------------------
# 1. Per-view cost


def bench_speed(dataset, features: Path, gmodel: GlobalModel, net: RenderNet, sizes, threads, num_views: int,
                reps: int, seed: int, device) -> list[dict]:
    conf = {**build_conf, "device": str(device)}
    provider = virtual_sources.SourceProvider(dataset, features, conf, device)
    picked = pick_views(dataset, provider, np.random.default_rng(seed), num_views)
    teacher = XFeat({"dense": True, "max_keypoints": 4096}).eval().to(device)
    net = net.to(device).eval()
    rows = []
    for size in sizes:
        # sources and target cameras of this size (prepared once: "sources already loaded")
        cases = []
        for view, names in picked:
            srcs, real = [], None
            for n in names:
                s, x = resized_source(provider.get(n), *(size or provider.get(n).size), teacher, device)
                srcs.append(s)
                real = x if real is None else real
            W, H = srcs[0].size
            cam = view["camera"]
            cam = cam if (cam["width"], cam["height"]) == (W, H) else \
                scale_camera(cam, W / cam["width"], H / cam["height"])
            cases.append((cam, np.asarray(view["cam_from_world"]), srcs, real))
        W, H = cases[0][2][0].size
        for t in (threads if device.type == "cpu" else [None]):
            if t is not None:
                torch.set_num_threads(t)
            tr, tf, ts, tt, kps, cover = [], [], [], [], [], []
            load_before = load()
            with torch.no_grad():
                for cam, T, srcs, real in cases:
                    for rep in range(reps + 1):  # the first is a warm-up
                        dt_r, out = timed(lambda: render(cam, T, srcs), device)
                        dt_f, pred = timed(lambda: net(network_inputs([out])), device)
                        kp = out["keypoints"][None].float()
                        dt_s, _ = timed(lambda: local_descriptors(net, pred, out, kp, (W, H)), device)
                        dt_t, _ = timed(lambda: teacher({"image": real}), device)
                        if rep:
                            tr.append(dt_r), tf.append(dt_f), ts.append(dt_s), tt.append(dt_t)
                    kps.append(len(out["keypoints"]))
                    cover.append(float(out["image_mask"].float().mean()))
            total = [a + b + c for a, b, c in zip(tr, tf, ts)]
            rows.append({"size": f"{W}x{H}", "threads": torch.get_num_threads() if t is not None else "cuda",
                         "device": str(device), "render": tr, "forward": tf, "sampling": ts, "total": total,
                         "render_forward": [a + b for a, b in zip(tr, tf)], "teacher": tt,
                         "keypoints": float(np.mean(kps)), "coverage": float(np.mean(cover)),
                         "load": f"{load_before} -> {load()}"})
    return rows


def print_speed(rows, num_views: int, reps: int, num_sources: int, target: float = 0.4):
    print(f"\nPer virtual view (ms, median / min over {num_views} views x {reps} reps; render from {num_sources} "
          "prepared sources of the target's size; forward = both branches incl. input assembly; teacher = XFeat "
          "dense, detection + descriptors, on a real image of the size)")
    print("| size | device | threads | render | RenderNet fwd | descr. sampling | total | render + fwd "
          f"(target < {1000 * target:.0f}) | teacher (XFeat) | ratio total / teacher | kp / coverage | load avg |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = stats(r["total"])[0] / stats(r["teacher"])[0]
        ok = "yes" if stats(r["render_forward"])[0] < target else "NO"
        print(f"| {r['size']} | {r['device']} | {r['threads']} | {fmt(r['render'])} | {fmt(r['forward'])} | "
              f"{fmt(r['sampling'])} | {fmt(r['total'])} | {fmt(r['render_forward'])} {ok} | {fmt(r['teacher'])} | "
              f"{ratio:.1f} | {r['keypoints']:.0f} / {100 * r['coverage']:.0f}% | {r['load']} |")


# ---------------------------------------------------------------------------------------------
# 2. Peak memory of builds


def valid_views(dataset, count: int, seed: int) -> list[dict]:
    """``count`` consecutive valid views (the sampling's order, by scan) from a seeded start."""
    views = vv.sample_poses(dataset, None, vv.resolve_conf(None))
    start = int(np.random.default_rng(seed).integers(len(views)))
    order = views[start:] + views[:start]
    kept, i, chunk = [], 0, 32
    while len(kept) < count and i < len(order):
        ok, _ = vv.filter_valid(order[i:i + chunk], dataset, vv.resolve_conf(None))
        kept += ok
        i += chunk
    if len(kept) < count:
        raise RuntimeError(f"only {len(kept)} valid virtual views, {count} asked")
    return kept[:count]


def write_poses(path: Path, views: list[dict]) -> Path:
    data = [{"name": v["name"], "camera": v["camera"], "cam_from_world": np.asarray(v["cam_from_world"]).tolist(),
             "floor": v.get("floor"), "scan": v.get("scan")} for v in views]
    path.write_text(json.dumps(data))
    return path


def build_run(run: Path, workdir: Path, data: Path, global_name: str, checkpoint: Path, poses: Path,
              tag: str, pose_cache: Path | None, threads: int | None = None) -> dict:
    """One build in a child process on fresh copies of the run's files: peak RSS, wall time, report."""
    out = workdir / f"build-{tag}"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    feats, glob = out / FEATURES, out / f"global-feats-xfeat-{global_name}.h5"
    shutil.copy(run / FEATURES, feats)
    shutil.copy(run / glob.name, glob)
    shutil.copy(filenames.global_model(run / glob.name), filenames.global_model(glob))
    if pose_cache is not None and pose_cache.is_file():
        shutil.copy(pose_cache, out / POSE_CACHE)  # the cutout poses, recovered once (not part of the measure)
    cmd = [sys.executable, "-m", "hloc_rendernet.build_virtual_db", "--dataset", str(data), "--features", str(feats),
           "--global_features", str(glob), "--checkpoint", str(checkpoint), "--outputs", str(out),
           "--poses", str(poses), "--no_validate"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    if threads:  # torch's intra-op threads of the child
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    log = (out / "build.log").open("w")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    log.close()
    if proc.returncode != 0:
        tail = (out / "build.log").read_text()[-3000:]
        raise RuntimeError(f"build {tag} failed (exit {proc.returncode}); log tail:\n{tail}")
    report = json.loads((out / "virtual-db-report.json").read_text())
    sources = set()
    names = list_h5_names(out / "virtual-geometry.h5")
    with h5py.File(out / "virtual-geometry.h5", "r") as fd:
        for name in names:
            sources.update(s.decode() if isinstance(s, bytes) else str(s) for s in fd[name]["sources"][()])
    res = {"tag": tag, "views": report["total"], "written": report["written"], "maxrss_mb": usage.ru_maxrss / 1024,
           "wall": wall, "s_per_view": report["seconds_per_view"], "sources": len(sources)}
    for p in (feats, glob):  # the copies are large: drop them once measured
        p.unlink()
    return res


def print_memory(results, n: int, threads: int):
    print(f"\nPeak memory of `python -m hloc_rendernet.build_virtual_db` (ru_maxrss of the child process, torch "
          f"{torch.__version__}, {threads} threads; N = {n} views, consecutive valid "
          "views from a seeded start, --no_validate)")
    print(f"| run | views | written | distinct source views (LRU cache {build_conf['source_cache']}) | peak RSS | "
          "wall (whole process) | build s / view |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['tag']} | {r['views']} | {r['written']} | {r['sources']} | {r['maxrss_mb']:.0f} MB | "
              f"{r['wall']:.0f} s | {r['s_per_view']:.2f} s |")
    if len(results) >= 2:
        a, b = results[0], results[-1]
        print(f"\nGrowth {a['tag']} -> {b['tag']}: {b['maxrss_mb'] - a['maxrss_mb']:+.0f} MB "
              f"({100 * (b['maxrss_mb'] / a['maxrss_mb'] - 1):+.1f}%) for {b['written'] - a['written']} more views.")



# ---------------------------------------------------------------------------------------------
# Synthetic mode (no --run)


def synthetic_case(size, seed: int = 0, k: int = 4):
    """(target camera, target cam_from_world, k SourceViews) of a generated floor at size (W, H)."""
    from hloc_rendernet.geometry import look_at_rotation, pose_matrix
    from hloc_rendernet.render import select_sources
    from hloc_rendernet.datasets import synthetic
    scene = synthetic.build_floor("tiny", seed, "DUC1")
    cam = synthetic.cutout_camera({"base": "tiny", "cutout_size": tuple(size)})
    teacher = XFeat({"dense": True, "max_keypoints": 4096}).eval()
    cands = [(si, yaw, synthetic.cutout_pose(T_ws, yaw, 0))
             for si, (_, T_ws) in enumerate(scene.scans) for yaw in synthetic.CUTOUT_YAWS]
    T_ws = scene.scans[0][1]
    c = T_ws[:3, 3] + np.array([0.4, 0.3, 0.0])
    R = look_at_rotation(15, 0) @ T_ws[:3, :3].T
    target = pose_matrix(R, -R @ c)
    srcs = []
    for i in select_sources(target, np.stack([p for *_, p in cands]), k=k):
        si, yaw, T = cands[i]
        rgb, xyz = synthetic.render_view(scene, cam, T)
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            f = teacher({"image": x})
        srcs.append(SourceView.from_arrays(rgb, xyz, cam, T, f, name=f"{si}/{yaw}"))
    return cam, target, srcs


def import_ref(ref: str, tmp: Path):
    """(render module, rendernet module) of the commit ``ref``, imported as package ``hloc_rendernet_ref``."""
    import importlib
    root = Path(__file__).resolve().parents[1]
    tar = subprocess.run(["git", "-C", str(root), "archive", ref, "hloc_rendernet"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    (tmp / "hloc_rendernet").rename(tmp / "hloc_rendernet_ref")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("hloc_rendernet_ref.render"), importlib.import_module("hloc_rendernet_ref.rendernet")


def bench_synthetic(sizes, threads, reps: int, seed: int, against: str | None):
    from hloc_rendernet import render as render_mod, rendernet as net_mod
    impls = {"new": (render_mod, net_mod)}
    tmp = tempfile.TemporaryDirectory()
    if against:
        impls = {"ref": import_ref(against, Path(tmp.name)), **impls}
    torch.manual_seed(seed)
    state = None
    for size in sizes:
        cam, T, srcs0 = synthetic_case(size or (512, 384), seed)
        W, H = cam["width"], cam["height"]
        run = {}
        for name, (rm, nm) in impls.items():
            srcs = [rm.SourceView(s.image, s.xyz, s.camera, s.cam_from_world, s.dense, s.keypoints, s.scores,
                                  s.descriptors, s.name) for s in srcs0]
            net = nm.RenderNet({"descriptor_dim": 64, "global_dim": 256}).eval()
            state = net.state_dict() if state is None else state
            net.load_state_dict(state)  # the same seeded weights for every implementation
            net.eval()
            run[name] = (rm, nm, srcs, net)
        for t in threads:
            torch.set_num_threads(t)
            times = {name: {"render": [], "forward": [], "sampling": []} for name in run}
            outs = {}
            with torch.inference_mode():
                for rep in range(reps + 1):  # the first is a warm-up; implementations alternate
                    for name, (rm, nm, srcs, net) in run.items():
                        dt_r, out = timed(lambda: rm.render(cam, T, srcs), torch.device("cpu"))
                        dt_f, pred = timed(lambda: net(nm.network_inputs([out])), torch.device("cpu"))
                        kp = out["keypoints"][None].float()
                        dt_s, desc = timed(lambda: nm.keypoint_descriptors(
                            pred["dense_descriptors"], out["features"][None].float(),
                            out["feature_mask"][None, None].float(), out["descriptors"][None].float(), kp, (W, H),
                            build_conf["local_descriptors"], net.sampler), torch.device("cpu"))
                        outs[name] = (out, pred, desc)
                        if rep:
                            for k, v in (("render", dt_r), ("forward", dt_f), ("sampling", dt_s)):
                                times[name][k].append(v)
            print(f"\nSynthetic view {W}x{H}, {t} thread(s), {len(srcs0)} sources, "
                  f"{len(outs['new'][0]['keypoints'])} keypoints, coverage "
                  f"{100 * float(outs['new'][0]['image_mask'].float().mean()):.0f}%; median / min ms over {reps} "
                  f"reps (load avg {load()})")
            print("| code | render | RenderNet fwd | sampling | total |")
            print("|---|---|---|---|---|")
            for name, tt in times.items():
                total = [a + b + c for a, b, c in zip(tt["render"], tt["forward"], tt["sampling"])]
                print(f"| {against if name == 'ref' else 'working tree'} | {fmt(tt['render'])} | "
                      f"{fmt(tt['forward'])} | {fmt(tt['sampling'])} | {fmt(total)} |")
            if "ref" in times:
                med = {n: {k: np.median(v) for k, v in tt.items()} for n, tt in times.items()}
                ratio = {k: med["new"][k] / med["ref"][k] for k in med["new"]}
                tot = sum(med["new"].values()) / sum(med["ref"].values())
                print("ratios new / ref (medians): " + ", ".join(f"{k} {v:.2f}" for k, v in ratio.items())
                      + f", total {tot:.2f}")
                (o_r, p_r, d_r), (o_n, p_n, d_n) = outs["ref"], outs["new"]
                diff = {k: float((o_n[k].double() - o_r[k].double()).abs().nan_to_num(0).max())
                        if o_n[k].numel() else 0.0 for k in o_r if o_r[k].shape == o_n[k].shape}
                diff.update({f"net.{k}": float((p_n[k] - p_r[k]).abs().max()) for k in p_r})
                diff["sampled descriptors"] = float((d_n - d_r).abs().max())
                print("max abs differences new - ref: " + ", ".join(f"{k} {v:.2g}" for k, v in diff.items()))
    tmp.cleanup()

# ---------------------------------------------------------------------------------------------
# Main


def main(run: Path, data: Path, global_name: str, checkpoint: Path | None, sizes, threads, num_views: int,
         reps: int, memory_views: int, seed: int, workdir: Path | None, inloc_views: int = INLOC_VIEWS,
         speed: bool = True, memory: bool = True, cuda: bool = True, build_threads: int | None = None):
    tmp = tempfile.TemporaryDirectory() if workdir is None else None
    work = Path(tmp.name if tmp else workdir)
    work.mkdir(parents=True, exist_ok=True)
    gm_path = filenames.global_model(run / f"global-feats-xfeat-{global_name}.h5")
    gmodel = GlobalModel.load(gm_path)
    if checkpoint is None:
        checkpoint = untrained_checkpoint(work / f"rendernet-untrained-{global_name}.pt", gmodel, seed)
        which = f"untrained RenderNet (global_dim {gmodel.dim}, {global_name} teacher), seed {seed}"
    else:
        which = f"checkpoint {checkpoint}"
    from hloc_rendernet.rendernet import load_model
    net, _ = load_model(checkpoint)
    dataset = InLocDataset(data, cache_dir=work)  # cutout poses recovered once, cached in work
    print(f"bench_rendernet: run {run}, {which}; torch {torch.__version__}, {os.cpu_count()} CPUs, "
          f"load avg {load()}")
    rows = []
    if speed:
        features = run / FEATURES  # read only (SourceProvider opens it read-only)
        for device in ["cpu"] + (["cuda"] if cuda and torch.cuda.is_available() else []):
            rows += bench_speed(dataset, features, gmodel, net, sizes, threads, num_views, reps, seed,
                                torch.device(device))
        torch.set_num_threads(max(threads))
        print_speed(rows, num_views, reps, build_conf["num_sources"])
    dataset.save_pose_cache()
    mem = []
    if memory:
        views = valid_views(dataset, 4 * memory_views, seed)
        dataset.save_pose_cache()
        for mult in (1, 4):
            poses = write_poses(work / f"poses-{mult}x.json", views[:mult * memory_views])
            mem.append(build_run(run, work, data, global_name, checkpoint, poses, f"{mult}x",
                                 work / POSE_CACHE, build_threads))
        print_memory(mem, memory_views, build_threads or DEFAULT_THREADS)
    if rows or mem:
        print(f"\nExtrapolation to an InLoc-scale build ({inloc_views:,} virtual views)")
        print("| basis | device | s / view | x views |")
        print("|---|---|---|---|")
        for r in rows:
            med = stats(r["total"])[0]
            print(f"| render + fwd + sampling, {r['size']}, {r['threads']} threads | {r['device']} | {med:.3f} | "
                  f"{med * inloc_views / 60:.1f} min |")
        for m in mem[-1:]:
            print(f"| whole build ({m['tag']}: I/O, source loading, writing), {m['written']} views | "
                  f"{'cuda' if torch.cuda.is_available() else 'cpu'} | {m['s_per_view']:.3f} | "
                  f"{m['s_per_view'] * inloc_views / 60:.1f} min |")
    print(f"\nload avg at the end: {load()}")
    if tmp:
        tmp.cleanup()
    return rows, mem


def parse_size(s: str):
    if s == "native":
        return None
    w, h = s.lower().split("x")
    return int(w), int(h)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path,
                        help="a benchmark run: dataset/ + the real database's hloc files (read only); without it, "
                             "synthetic views only (see the docstring)")
    parser.add_argument("--against", help="synthetic mode: a git commit whose renderer and RenderNet run "
                                          "interleaved with the working tree's")
    parser.add_argument("--data", type=Path, help="dataset dir (default RUN/dataset)")
    parser.add_argument("--global", dest="global_name", default="vlad", choices=["vlad", "gem"])
    parser.add_argument("--checkpoint", type=Path, help="RenderNet checkpoint (default: an untrained one)")
    parser.add_argument("--sizes", nargs="+", help="WxH, or 'native' (the cutouts' size); default 640x480 native "
                                                  "with --run, 512x384 without")
    parser.add_argument("--threads", nargs="+", type=int, help="default 1 2 with --run, 1 without")
    parser.add_argument("--views", type=int, default=3, help="virtual views timed")
    parser.add_argument("--reps", type=int, help="default 5 with --run, 15 without")
    parser.add_argument("--memory_views", type=int, default=16, help="N: builds of N and 4N views")
    parser.add_argument("--inloc_views", type=int, default=INLOC_VIEWS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", type=Path, default=Path("outputs/bench_rendernet"),
                        help="work files and the cutout pose cache (recovered once, ~2 min); the build copies of the "
                             "h5 files are deleted after each build")
    parser.add_argument("--build_threads", type=int,
                        help="torch threads of the build processes (default: torch's default, the CPU count)")
    parser.add_argument("--no_speed", action="store_true")
    parser.add_argument("--no_memory", action="store_true")
    parser.add_argument("--no_cuda", action="store_true")
    parser.add_argument("--json", type=Path, help="write the rows (seconds), their medians and the builds here")
    args = parser.parse_args()
    if args.run is None:
        if args.json:
            parser.error("--json writes the rows of a --run folder's bench")
        bench_synthetic([parse_size(s) for s in args.sizes or ["512x384"]], args.threads or [1], args.reps or 15,
                        args.seed, args.against)
        sys.exit(0)
    if args.against:
        parser.error("--against compares on synthetic views: leave out --run")
    args.sizes, args.threads, args.reps = args.sizes or ["640x480", "native"], args.threads or [1, 2], args.reps or 5
    report = provenance.report_record(args.json, "bench_rendernet")  # a file not ours: refused before the work
    rows, mem = main(args.run, args.data or args.run / "dataset", args.global_name, args.checkpoint,
                     [parse_size(s) for s in args.sizes], args.threads, args.views, args.reps, args.memory_views,
                     args.seed, args.workdir, args.inloc_views, not args.no_speed, not args.no_memory,
                     not args.no_cuda, args.build_threads)
    if args.json:
        for r in rows:  # medians beside the samples; the extrapolation as printed
            r["median_s"] = {k: stats(r[k])[0] for k in ("render", "forward", "sampling", "total",
                                                          "render_forward", "teacher")}
            r["inloc_minutes"] = r["median_s"]["total"] * args.inloc_views / 60
        provenance.write_text(args.json, json.dumps({"speed": rows, "memory": mem, "inloc_views": args.inloc_views,
                                                     "torch": torch.__version__, "cuda": torch.cuda.is_available()},
                                                    indent=1), report)
