"""The fast matcher and the per-query match_features give today's outputs, tie for tie, pair for pair."""

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hloc_rendernet import extract_features, extract_global, match_features, pairs_from_retrieval
from hloc_rendernet.datasets.inloc import InLocDataset
from hloc_rendernet.io import names_to_pair, names_to_pair_old, open_h5, parse_pairs, write_group, write_pairs
from hloc_rendernet.teachers import get_model
from hloc_rendernet.teachers.matchers import NearestNeighbor, mutual_nearest

SEED = 0
CONFS = [{"do_mutual_check": True}, {"do_mutual_check": False}, {"ratio_threshold": 0.8},
         {"ratio_threshold": 0.95, "distance_threshold": 0.9}, {"distance_threshold": 0.7},
         {"do_mutual_check": False, "ratio_threshold": 0.8}]


# ----------------------------------------------------------------------------- the matcher before this change,
# frozen here as the specification (matchers._nearest and NearestNeighbor._forward of commit 8afcfb6)

def _nearest_frozen(sim, ratio_threshold, distance_threshold):
    k = 2 if ratio_threshold and sim.shape[-1] > 1 else 1
    top, idx = sim.topk(k, dim=-1)
    dist = 2 * (1 - top)
    ok = torch.ones_like(idx[..., 0], dtype=torch.bool)
    if k == 2:
        ok &= dist[..., 0] <= ratio_threshold**2 * dist[..., 1]
    if distance_threshold:
        ok &= dist[..., 0] <= distance_threshold**2
    return torch.where(ok, idx[..., 0], -1), top[..., 0]


def frozen_nn(conf, d0, d1):
    conf = {**NearestNeighbor.default_conf, **conf}
    B, _, N0 = d0.shape
    if N0 == 0 or d1.shape[-1] == 0:
        return {"matches0": torch.full((B, N0), -1, dtype=torch.long), "matching_scores0": d0.new_zeros((B, N0))}
    sim = torch.einsum("bdn,bdm->bnm", F.normalize(d0.float(), dim=1), F.normalize(d1.float(), dim=1))
    m0, s0 = reference(sim, conf["ratio_threshold"], conf["distance_threshold"], conf["do_mutual_check"])
    return {"matches0": m0, "matching_scores0": torch.where(m0 >= 0, (s0 + 1) / 2, 0.0)}


def reference(sim, rt, dt, mutual):
    m0, s0 = _nearest_frozen(sim, rt, dt)
    if mutual:
        m1, _ = _nearest_frozen(sim.transpose(1, 2), rt, dt)
        back = torch.gather(m1, 1, m0.clamp(min=0))
        m0 = torch.where((m0 >= 0) & (back == torch.arange(sim.shape[1], device=sim.device)), m0, -1)
    return m0, s0


def frozen_match_from_paths(conf, pairs_path, match_path, features):
    """match_features.match_from_paths before this change (one pair at a time, one open per pair)."""
    pairs = match_features.unique_new_pairs(parse_pairs(pairs_path), match_path)
    model = get_model(conf["model"]["name"])(conf["model"]).eval()
    fake = {"nearest_neighbor": lambda data: frozen_nn(conf["model"], data["descriptors0"], data["descriptors1"])}
    run = fake.get(conf["model"]["name"], model)
    with open_h5(features) as fd, torch.no_grad():
        for q, r in pairs:
            pred = run({**match_features._read(fd, q, 0), **match_features._read(fd, r, 1)})
            out = {"matches0": pred["matches0"][0].short().numpy(),
                   "matching_scores0": pred["matching_scores0"][0].half().numpy()}
            with open_h5(match_path, "a") as mfd:
                write_group(mfd, names_to_pair(q, r), out)
    return match_path


def assert_same(conf, d0, d1):
    new = NearestNeighbor(conf)({"descriptors0": d0, "descriptors1": d1})
    old = frozen_nn(conf, d0, d1)
    assert torch.equal(new["matches0"], old["matches0"]), conf
    # what match_features stores: int16 matches, float16 scores
    assert np.array_equal(new["matching_scores0"].half().numpy().view(np.uint16),
                          old["matching_scores0"].half().numpy().view(np.uint16)), conf
    assert new["matches0"].dtype == torch.long


def contents(path):
    out = {}
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda n, o: out.__setitem__(n, (o.dtype.str, o[()].tobytes()))
                      if isinstance(o, h5py.Dataset) else None)
    return out


# ----------------------------------------------------------------------------- random descriptors, ties, edges

@pytest.mark.parametrize("conf", CONFS)
@pytest.mark.parametrize("n0,n1", [(300, 257), (64, 64), (1, 1), (1, 40), (40, 1), (5, 3), (0, 7), (7, 0), (130, 2)])
def test_nn_equals_reference_on_random_descriptors(conf, n0, n1):
    g = torch.Generator().manual_seed(SEED + 7 * n0 + n1)
    for B in (1, 2):
        d0, d1 = torch.randn(B, 16, n0, generator=g), torch.randn(B, 16, n1, generator=g)
        assert_same(conf, d0, d1)


@pytest.mark.parametrize("conf", CONFS)
@pytest.mark.parametrize("n", [12, 200])
def test_nn_equals_reference_with_duplicated_descriptors(conf, n):
    """Duplicates in either image and exact copies across images: equal maxima, where topk's tie-breaking
    (first index for k=1, not for k=2, another rule under 64 entries) must be reproduced."""
    g = torch.Generator().manual_seed(SEED + n)
    d0 = torch.randn(1, 8, n, generator=g)
    d1 = torch.randn(1, 8, n + 3, generator=g)
    d0[..., 1::3] = d0[..., 0:1]  # a third of image 0 is one descriptor
    d1[..., : n // 2] = d0[..., : n // 2]  # exact copies across: similarity 1, distance 0, passes any test
    d1[..., -3:] = d1[..., :3]  # and repeats in image 1
    assert_same(conf, d0, d1)
    assert_same(conf, d1, d0)
    # integer-valued descriptors: many exact ties of non-maximal values too
    q0 = torch.randint(-1, 2, (1, 4, n), generator=g).float()
    q1 = torch.randint(-1, 2, (1, 4, n + 1), generator=g).float()
    assert_same(conf, q0, q1)
    assert_same(conf, torch.zeros(1, 4, n), torch.zeros(1, 4, 3))  # all similarities 0


def test_nn_picks_the_reference_index_on_ties():
    """The tie-breaking the reference has: a row tied between columns 2 and 5."""
    d1 = torch.eye(6)[None]
    d1[..., 5] = d1[..., 2]
    d0 = torch.eye(6)[None, :, [2, 0]]
    for conf in ({"do_mutual_check": False}, {"do_mutual_check": True}):
        new = NearestNeighbor(conf)({"descriptors0": d0, "descriptors1": d1})["matches0"]
        assert torch.equal(new, frozen_nn(conf, d0, d1)["matches0"])


@pytest.mark.parametrize("n0", [50, 300])
def test_nn_keeps_one_of_two_equal_rows(n0):
    """Two equal descriptors of image 0 have the same nearest neighbour, which can give back only one of them."""
    g = torch.Generator().manual_seed(SEED + n0)
    d0, d1 = torch.randn(1, 8, n0, generator=g), torch.randn(1, 8, 70, generator=g)
    d0[..., 7] = d0[..., 3]
    d0[..., 20:40] = d0[..., 0:20]
    for conf in CONFS:
        assert_same(conf, d0, d1)
    m0 = NearestNeighbor()({"descriptors0": d0, "descriptors1": d1})["matches0"][0]
    assert (m0[[3, 7]] >= 0).sum() <= 1


def test_mutual_nearest_leaves_sim_unchanged_and_takes_nan():
    g = torch.Generator().manual_seed(SEED)
    sim = torch.rand(100, 90, generator=g)
    sim[:, 3] = sim[:, 7]
    before = sim.clone()
    mutual_nearest(sim, 0.8, None, True)
    assert torch.equal(sim, before)
    sim[4, 5] = float("nan")
    for rt, mutual in ((None, True), (0.8, False)):
        m0, s0 = mutual_nearest(sim, rt, None, mutual)
        r0, rs0 = reference(sim[None], rt, None, mutual)
        assert torch.equal(m0, r0[0]) and torch.equal(s0.isnan(), rs0[0].isnan())


def test_nn_on_4096_keypoints_equals_reference():
    """4096 keypoints, 64-d (the benchmark's), against 1500 (a short last block), with duplicated keypoints as
    projected views give and near copies."""
    g = torch.Generator().manual_seed(SEED)
    d0, d1 = torch.randn(1, 64, 4096, generator=g), torch.randn(1, 64, 1500, generator=g)
    d1[..., 100:110] = d1[..., 90:100]
    d1[..., 1000:1100] = d0[..., 2000:2100] + 0.3 * torch.randn(1, 64, 100, generator=g)
    for conf in ({"do_mutual_check": True}, {"ratio_threshold": 0.8}):
        assert_same(conf, d0, d1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_nn_equals_reference_on_cuda():
    """On the GPU too, ties included (topk of CUDA breaks ties its own way: the tied lines go to it as well)."""
    g = torch.Generator().manual_seed(SEED)
    d0, d1 = torch.randn(1, 64, 4096, generator=g), torch.randn(1, 64, 3000, generator=g)
    d0[..., 7] = d0[..., 3]
    d1[..., 100:110] = d1[..., 90:100]
    d1[..., :50] = d0[..., :50]
    for conf in CONFS:
        new = NearestNeighbor(conf)({"descriptors0": d0.cuda(), "descriptors1": d1.cuda()})
        sim = torch.einsum("bdn,bdm->bnm", F.normalize(d0.cuda(), dim=1), F.normalize(d1.cuda(), dim=1))
        full = {**NearestNeighbor.default_conf, **conf}
        m0, _ = reference(sim, full["ratio_threshold"], full["distance_threshold"], full["do_mutual_check"])
        assert torch.equal(new["matches0"], m0), conf


# ----------------------------------------------------------------------------- match_features on the tiny preset

@pytest.fixture(scope="module")
def tiny_files(tiny_dataset_of, tmp_path_factory):
    """XFeat features of the tiny preset (a part of its database and 3 queries) and pairs retrieved by GeM."""
    root = tiny_dataset_of(0)
    ds = InLocDataset(root)
    db, queries = ds.database_names()[:16], ds.query_names()[:3]
    out = tmp_path_factory.mktemp("match-speed")
    feats = extract_features.main(extract_features.with_resize_max(extract_features.confs["xfeat"], 320), root, out,
                                  image_list=db + queries)
    glob = extract_global.main(extract_global.confs["gem"], root, out, db_list=db, query_list=queries,
                               local_features=feats)
    pairs = pairs_from_retrieval.main(glob, out / "pairs.txt", 5, query_list=queries, db_list=db)
    return root, feats, pairs, out


@pytest.mark.parametrize("conf", ["NN-mutual", "NN-ratio"])
def test_match_from_paths_equals_reference_on_tiny(conf, tiny_files, tmp_path):
    _, feats, pairs, _ = tiny_files
    listed = parse_pairs(pairs)
    assert len({q for q, _ in listed}) > 1 and len(listed) > 5
    new = match_features.main(match_features.confs[conf], pairs, feats, matches=tmp_path / "new.h5")
    old = frozen_match_from_paths(match_features.confs[conf], pairs, tmp_path / "old.h5", feats)
    a, b = contents(new), contents(old)
    assert set(a) == set(b) == {f"{names_to_pair(q, r)}/{k}" for q, r in listed
                                for k in ("matches0", "matching_scores0")}
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]][:3]


def test_match_from_paths_lighterglue_equals_per_pair_calls(tiny_files, tmp_path):
    _, feats, pairs, _ = tiny_files
    few = tmp_path / "few.txt"
    listed = parse_pairs(pairs)
    write_pairs(few, listed[:2] + [p for p in listed if p[0] != listed[0][0]][:1])
    conf = match_features.confs["lighterglue"]
    new = match_features.main(conf, few, feats, matches=tmp_path / "new.h5")
    old = frozen_match_from_paths(conf, few, tmp_path / "old.h5", feats)
    a, b = contents(new), contents(old)
    assert set(a) == set(b) and len(a) == 6
    assert all(a[k] == b[k] for k in a)


def test_match_from_paths_resume_both_orders_and_overwrite(tiny_files, tmp_path):
    """Pairs stored are skipped, a pair listed twice (either order) is matched once, and overwrite deletes the
    copies stored the other way round or under the old key, as before."""
    _, feats, pairs, _ = tiny_files
    listed = parse_pairs(pairs)
    conf = match_features.confs["NN-mutual"]
    path = tmp_path / "m.h5"
    mixed = tmp_path / "mixed.txt"
    write_pairs(mixed, listed[:3] + [(r, q) for q, r in listed[:3]] + listed[:2])
    match_features.main(conf, mixed, feats, matches=path)
    assert set(contents(path)) == {f"{names_to_pair(q, r)}/{k}" for q, r in listed[:3]
                                   for k in ("matches0", "matching_scores0")}
    (q, r), (q2, r2) = listed[0], listed[1]
    with h5py.File(path, "a") as fd:
        fd[names_to_pair(q, r)].attrs["marker"] = 1
        fd[names_to_pair_old(q2, r2)] = fd[names_to_pair(q2, r2)]  # a copy under hloc's old key
        del fd[names_to_pair(q2, r2)]
    match_features.main(conf, pairs, feats, matches=path)  # resume: only the missing pairs are matched
    with h5py.File(path, "r") as fd:
        assert fd[names_to_pair(q, r)].attrs.get("marker") == 1
        assert names_to_pair(q2, r2) not in fd and names_to_pair_old(q2, r2) in fd
    rev = tmp_path / "rev.txt"
    write_pairs(rev, [(r, q), (q2, r2)])
    match_features.main(conf, rev, feats, matches=path, overwrite=True)
    found = contents(path)
    with h5py.File(path, "r") as fd:
        assert names_to_pair(q, r) not in fd and names_to_pair(r, q) in fd
        assert names_to_pair_old(q2, r2) not in fd and names_to_pair(q2, r2) in fd
    ref = frozen_match_from_paths(conf, rev, tmp_path / "ref.h5", feats)
    for key, value in contents(ref).items():
        assert found[key] == value


def test_writer_errors_propagate(tiny_files, tmp_path, monkeypatch):
    _, feats, pairs, _ = tiny_files

    def broken(fd, name, data, *args, **kwargs):
        raise OSError(f"disk full while writing {name}")
    monkeypatch.setattr(match_features, "write_group", broken)
    with pytest.raises(OSError, match="disk full"):
        match_features.main(match_features.confs["NN-mutual"], pairs, feats, matches=tmp_path / "m.h5")
