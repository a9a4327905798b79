"""hloc-format steps: features.h5, global-feats.h5, pairs, matches.h5 (schemas, skipping, errors)."""

import cv2
import h5py
import numpy as np
import pytest
import torch
from skimage import data

from hloc_rendernet import extract_features, extract_global, match_features, pairs_from_retrieval
from hloc_rendernet.io import FormatError, names_to_pair, parse_pairs, read_global, read_matches, write_pairs
from hloc_rendernet.teachers.global_descriptors import GlobalModel
from hloc_rendernet.teachers.xfeat import XFeat


DB = ["astronaut", "coffee", "chelsea", "rocket", "camera", "immunohistochemistry", "brick", "coins", "clock",
      "hubble_deep_field", "retina", "page"]
QUERIES = ["astronaut", "coffee", "rocket"]
# query = warp(2x upscale of its db image, G): db pixel -> query pixel is G @ UP (hloc pixel centres)
G = np.array([[0.92, 0.06, 28.0], [-0.05, 0.95, 18.0], [6e-5, -3e-5, 1.0]])
UP = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])
XFEAT = {**extract_features.confs["xfeat"], "model": {**extract_features.confs["xfeat"]["model"],
                                                      "max_keypoints": 1024},
         "preprocessing": {"grayscale": False, "resize_max": 320}}


def rgb(name):
    im = getattr(data, name)()
    im = np.stack([im] * 3, -1) if im.ndim == 2 else im[..., :3]
    return cv2.resize(np.ascontiguousarray(im), (320, 240), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("images")
    (root / "db").mkdir()
    (root / "query").mkdir()
    for n in DB:
        cv2.imwrite(str(root / "db" / f"{n}.png"), rgb(n)[..., ::-1])
    for n in QUERIES:
        big = cv2.resize(rgb(n), (640, 480), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(root / "query" / f"{n}.jpg"), cv2.warpPerspective(big, G, (640, 480))[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    return root, [f"db/{n}.png" for n in DB], [f"query/{n}.jpg" for n in QUERIES]


@pytest.fixture(scope="module")
def features(dataset, tmp_path_factory):
    root, _, _ = dataset
    return extract_features.main(XFEAT, root, tmp_path_factory.mktemp("outputs"))


def datasets_of(path):
    out = {}
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda n, o: out.__setitem__(n, (o.shape, o.dtype, dict(o.attrs)))
                      if isinstance(o, h5py.Dataset) else None)
    return out


def test_features_h5_has_hlocs_schema(dataset, features):
    root, db, queries = dataset
    assert features.name == "feats-xfeat-n4096-r1024.h5"
    found = datasets_of(features)
    assert {k.rsplit("/", 1)[0] for k in found} == set(db + queries)
    for name in db + queries:
        keys = {k.rsplit("/", 1)[1] for k in found if k.rsplit("/", 1)[0] == name}
        assert keys == {"keypoints", "descriptors", "scores", "image_size"}
        (n, two), kdt, attrs = found[f"{name}/keypoints"]
        assert two == 2 and 50 < n <= 1024 and kdt == np.float16
        assert found[f"{name}/descriptors"][:2] == ((64, n), np.float16)
        assert found[f"{name}/scores"][:2] == ((n,), np.float16)
        assert found[f"{name}/image_size"][:2] == ((2,), np.int64)
        assert np.isclose(attrs["uncertainty"], 2.0 if name.startswith("query") else 1.0)
    with h5py.File(features, "r") as fd:
        assert fd["query/rocket.jpg/image_size"][()].tolist() == [640, 480]
        assert fd["db/rocket.png/image_size"][()].tolist() == [320, 240]
        kp = fd["query/rocket.jpg/keypoints"][()].astype(np.float32)
        assert kp.min() >= 0 and kp[:, 0].max() <= 639.5 and kp[:, 1].max() <= 479.5 and kp[:, 0].max() > 400


def test_features_keypoints_rescaled_with_hlocs_rule(dataset, features):
    root, _, queries = dataset
    data_ = extract_features.load_image(root / queries[0], XFEAT["preprocessing"])
    assert data_["image"].shape == (3, 240, 320) and data_["original_size"].tolist() == [640, 480]
    pred = XFeat(XFEAT["model"])({"image": torch.from_numpy(data_["image"])[None]})
    expected = (pred["keypoints"][0].numpy() + 0.5) * 2 - 0.5
    with h5py.File(features, "r") as fd:
        stored = fd[queries[0]]["keypoints"][()]
    assert np.allclose(stored, expected, atol=0.25)  # float16 rounding only
    out, unc = extract_features.to_original({"keypoints": np.array([[0.0, 0.0], [319, 239]], np.float32)},
                                            (1, 3, 240, 320), np.array([640, 480]))
    assert out["keypoints"].tolist() == [[0.5, 0.5], [638.5, 478.5]] and unc == 2


def test_features_full_precision_and_dense(dataset, tmp_path):
    root, db, _ = dataset
    path = extract_features.main(XFEAT, root, tmp_path, as_half=False, image_list=db[:2])
    found = datasets_of(path)
    assert {v[1] for k, v in found.items() if not k.endswith("image_size")} == {np.dtype(np.float32)}
    dense_conf = {**extract_features.confs["xfeat-dense"], "preprocessing": XFEAT["preprocessing"]}
    path = extract_features.main(dense_conf, root, tmp_path, image_list=db[:1])
    found = datasets_of(path)
    # the network sees 320 x 240 resized to multiples of 32 (320 x 224): a 40 x 28 map
    assert found[f"{db[0]}/dense_descriptors"][:2] == ((64, 28, 40), np.float16)


def test_features_skip_existing_and_overwrite(dataset, tmp_path):
    root, db, _ = dataset
    listing = tmp_path / "list.txt"
    listing.write_text(f"# database\n{db[0]}\n\n{db[1]} extra columns ignored\n")
    path = extract_features.main(XFEAT, root, tmp_path, image_list=listing)
    assert sorted(datasets_of(path)) and {k.rsplit("/", 1)[0] for k in datasets_of(path)} == set(db[:2])
    with h5py.File(path, "a") as fd:
        fd[db[0]].attrs["marker"] = 1
    extract_features.main(XFEAT, root, tmp_path, image_list=db[:3])
    with h5py.File(path, "r") as fd:
        assert fd[db[0]].attrs.get("marker") == 1 and db[2] in fd
    # same record, made by this process: reused (another process would recompute it under overwrite)
    extract_features.main(XFEAT, root, tmp_path, image_list=db[:1], overwrite=True)
    with h5py.File(path, "r") as fd:
        assert fd[db[0]].attrs.get("marker") == 1
    # another conf (as_half) is refused, then replaces the file with overwrite
    with pytest.raises(ValueError, match="as_half was true, now false.*--overwrite"):
        extract_features.main(XFEAT, root, tmp_path, image_list=db[:1], as_half=False)
    extract_features.main(XFEAT, root, tmp_path, image_list=db[:1], as_half=False, overwrite=True)
    with h5py.File(path, "r") as fd:
        assert "marker" not in fd[db[0]].attrs and "__partial__" not in fd


def test_extract_features_errors(dataset, tmp_path):
    root, db, _ = dataset
    with pytest.raises(FileNotFoundError, match="db/missing.png"):
        extract_features.main(XFEAT, root, tmp_path, image_list=[db[0], "db/missing.png"])
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    (bad_dir / "broken.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")
    with pytest.raises(FormatError, match="broken.jpg"):
        extract_features.main(XFEAT, bad_dir, tmp_path / "out")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="No image.*empty"):
        extract_features.main(XFEAT, empty, tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        extract_features.main(XFEAT, tmp_path / "nowhere", tmp_path / "out")
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(b"garbage bytes, not HDF5" * 10)
    with pytest.raises(FormatError, match="corrupt.h5"):
        extract_features.main(XFEAT, root, feature_path=corrupt, image_list=db[:1])


def small_global_conf(kind):
    conf = dict(extract_global.confs[kind])
    conf["model"] = {**conf["model"], "pca_dim": 8, **({"num_words": 16} if kind == "vlad" else {})}
    if kind == "gem":
        conf["preprocessing"] = XFEAT["preprocessing"]
    return conf


@pytest.mark.parametrize("kind", ["vlad", "gem"])
def test_extract_global_and_retrieval(kind, dataset, features, tmp_path):
    root, db, queries = dataset
    conf = small_global_conf(kind)
    path = extract_global.main(conf, root, tmp_path, db_list=db, query_list=queries,
                               local_features=features if kind == "vlad" else None)
    assert path == tmp_path / f"{conf['output']}.h5"
    assert (tmp_path / f"{conf['output']}-model.npz").is_file()
    found = datasets_of(path)
    assert set(found) == {f"{n}/global_descriptor" for n in db + queries}
    assert {v[:2] for v in found.values()} == {((8,), np.dtype(np.float16))}
    desc = read_global(path, db + queries).astype(np.float32)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-2)

    pairs_path = pairs_from_retrieval.main(path, tmp_path / "pairs.txt", 2, query_prefix="query/", db_prefix="db/")
    pairs = parse_pairs(pairs_path)
    assert [r for q, r in pairs[::2]] == [q.replace("query/", "db/").replace(".jpg", ".png") for q in queries]
    assert all(q.startswith("query/") and r.startswith("db/") for q, r in pairs) and len(pairs) == 6

    # a second run loads the fitted model and skips what is there; overwrite refits and rewrites
    with h5py.File(path, "a") as fd:
        fd[db[0]].attrs["marker"] = 1
    local = features if kind == "vlad" else None
    extract_global.main(conf, root, tmp_path, db_list=db, query_list=queries, local_features=local)
    with h5py.File(path, "r") as fd:
        assert fd[db[0]].attrs.get("marker") == 1
    with pytest.raises(ValueError, match="inputs.db.count was"):
        extract_global.main(conf, root, tmp_path, db_list=db[:-1], local_features=local)
    other = {**conf, "model": {**conf["model"], "pca_dim": 4}}
    with pytest.raises(ValueError, match="overwrite=True"):
        extract_global.main(other, root, tmp_path, db_list=db, local_features=local)
    extract_global.main(other, root, tmp_path, db_list=db, query_list=queries, overwrite=True, local_features=local)
    assert {v[:2] for v in datasets_of(path).values()} == {((4,), np.dtype(np.float16))}


def test_extract_global_vlad_extracts_missing_local_features(dataset, tmp_path):
    root, db, queries = dataset
    path = extract_global.main(small_global_conf("vlad"), root, tmp_path, db_list=db[:10], query_list=queries[:1])
    assert (tmp_path / "feats-xfeat-n4096-r1024.h5").is_file()
    assert len(datasets_of(path)) == 11


def test_extract_global_errors(dataset, features, tmp_path):
    root, db, _ = dataset
    with pytest.raises(ValueError, match="db_list"):
        extract_global.main(small_global_conf("vlad"), root, tmp_path, local_features=features)
    with pytest.raises(KeyError, match="db/unknown.png"):
        extract_global.main(small_global_conf("vlad"), root, tmp_path, db_list=db + ["db/unknown.png"],
                            local_features=features)
    # gem with a features file without dense maps computes them from the images
    path = extract_global.main(small_global_conf("gem"), root, tmp_path, db_list=db, local_features=features)
    assert len(datasets_of(path)) == len(db)
    with pytest.raises(FileNotFoundError, match="db/unknown.png"):
        extract_global.main(small_global_conf("gem"), root, tmp_path, db_list=db + ["db/unknown.png"])


def test_extract_global_applies_a_fixed_model_fitted_elsewhere(dataset, features, tmp_path):
    # a model fitted on other images (train's generic global teacher, fitted on its sequences) describes this
    # database as it is: no fitting, the record names the model file, another model is refused without overwrite
    root, db, queries = dataset
    conf = small_global_conf("vlad")
    fitted = extract_global.main(conf, root, tmp_path / "fit", db_list=db[:6], local_features=features)
    model_file = fitted.parent / (fitted.stem + "-model.npz")
    before = model_file.read_bytes()
    out = extract_global.main(conf, root, global_path=tmp_path / "fixed.h5", db_list=db, query_list=queries,
                              local_features=features, fixed_model=model_file)
    assert model_file.read_bytes() == before and not (tmp_path / "fixed-model.npz").exists()
    model = GlobalModel.load(model_file)
    with h5py.File(features, "r") as fd:
        raw = model.aggregate(fd[db[-1]]["descriptors"][()].astype(np.float32))
    np.testing.assert_allclose(read_global(out, [db[-1]])[0], model.transform(raw[None])[0], atol=2e-3)
    assert len(datasets_of(out)) == len(db + queries)
    other = extract_global.main({**conf, "model": {**conf["model"], "pca_dim": 4}}, root, tmp_path / "fit4",
                                db_list=db[:6], local_features=features)
    with pytest.raises(ValueError, match="overwrite"):  # the same output, another fixed model
        extract_global.main(conf, root, global_path=out, db_list=db, local_features=features,
                            fixed_model=other.parent / (other.stem + "-model.npz"))
    assert len(datasets_of(out)) == len(db + queries)  # untouched
    with pytest.raises(ValueError, match="is a 'vlad' model, the conf names 'gem'"):
        extract_global.main(small_global_conf("gem"), root, global_path=tmp_path / "g.h5", db_list=db,
                            fixed_model=model_file)
    with pytest.raises(FileNotFoundError, match="fixed global model not found: .*nowhere.npz"):
        extract_global.main(conf, root, global_path=tmp_path / "g.h5", db_list=db, local_features=features,
                            fixed_model=tmp_path / "nowhere.npz")
    with pytest.raises(FileNotFoundError, match="nowhere.npz"):  # refused before VLAD's features are extracted
        extract_global.main(conf, root, tmp_path / "nowork", db_list=db, fixed_model=tmp_path / "nowhere.npz")
    assert not list((tmp_path / "nowork").glob("feats-*.h5"))
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="corrupt.npz cannot be read"):
        extract_global.main(conf, root, global_path=tmp_path / "g.h5", db_list=db, local_features=features,
                            fixed_model=corrupt)
    assert not (tmp_path / "g.h5").exists()


def test_pairs_from_retrieval_never_pairs_an_image_with_itself(tmp_path):
    names = [f"db/{i}.jpg" for i in range(5)]
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(5, 16)).astype(np.float32)
    desc[1] = desc[0] + 0.01
    path = tmp_path / "global.h5"
    with h5py.File(path, "w") as fd:
        for n, d in zip(names, desc):
            fd.create_dataset(f"{n}/global_descriptor", data=(d / np.linalg.norm(d)).astype(np.float16))
    pairs = parse_pairs(pairs_from_retrieval.main(path, tmp_path / "p.txt", 10, min_score=None))
    assert len(pairs) == 20 and all(q != r for q, r in pairs)
    assert pairs[0] == (names[0], names[1]) and pairs[4] == (names[1], names[0])
    with pytest.raises(KeyError, match="db/9.jpg"):
        pairs_from_retrieval.main(path, tmp_path / "p2.txt", 2, query_list=["db/9.jpg"])
    with pytest.raises(ValueError, match="No database name"):
        pairs_from_retrieval.main(path, tmp_path / "p3.txt", 2, db_prefix="nothing/")


@pytest.fixture(scope="module")
def pairs(dataset, tmp_path_factory):
    _, db, queries = dataset
    path = tmp_path_factory.mktemp("pairs") / "pairs.txt"
    write_pairs(path, [(q, q.replace("query/", "db/").replace(".jpg", ".png")) for q in queries]
                + [(queries[0], db[5])])
    return path


@pytest.mark.parametrize("conf", ["NN-mutual", "lighterglue"])
def test_match_features_schema_and_geometry(conf, dataset, features, pairs, tmp_path):
    _, _, queries = dataset
    path = match_features.main(match_features.confs[conf], pairs, features, matches=tmp_path / "m.h5")
    found = datasets_of(path)
    listed = parse_pairs(pairs)
    assert set(found) == {f"{names_to_pair(q, r)}/{k}" for q, r in listed for k in ("matches0", "matching_scores0")}
    with h5py.File(features, "r") as fd:
        kq = {q: fd[q]["keypoints"][()].astype(np.float64) for q, _ in listed}
        kr = {r: fd[r]["keypoints"][()].astype(np.float64) for _, r in listed}
    for q, r in listed:
        assert found[f"{names_to_pair(q, r)}/matches0"][:2] == ((len(kq[q]),), np.int16)
        assert found[f"{names_to_pair(q, r)}/matching_scores0"][:2] == ((len(kq[q]),), np.float16)
    for q, r in listed[:3]:  # true pairs: matches agree with the known homography
        m, scores = read_matches(path, q, r)
        proj = cv2.perspectiveTransform(kr[r][m[:, 1]][None], G @ UP)[0]
        err = np.linalg.norm(proj - kq[q][m[:, 0]], axis=1)
        assert len(m) > 40 and (err < 6).mean() > 0.7, (q, len(m), (err < 6).mean())
        assert np.all(scores > 0)


def test_match_features_skips_existing_and_overwrites(dataset, features, pairs, tmp_path):
    _, _, queries = dataset
    listed = parse_pairs(pairs)
    path = tmp_path / "m.h5"
    q, r = listed[0]
    match_features.main(match_features.confs["NN-mutual"], pairs, features, matches=path)
    with h5py.File(path, "a") as fd:
        fd[names_to_pair(q, r)].attrs["marker"] = 1
    reversed_pairs = tmp_path / "reversed.txt"
    write_pairs(reversed_pairs, [(b, a) for a, b in listed] + listed)
    match_features.main(match_features.confs["NN-mutual"], reversed_pairs, features, matches=path)
    found = datasets_of(path)
    assert len(found) == 2 * len(listed)  # nothing new: every pair is stored in one order
    with h5py.File(path, "r") as fd:
        assert fd[names_to_pair(q, r)].attrs.get("marker") == 1
    write_pairs(reversed_pairs, [(r, q)])
    with pytest.raises(ValueError, match="conf.model.ratio_threshold"):  # another conf: refused, overwrite replaces
        match_features.main(match_features.confs["NN-ratio"], reversed_pairs, features, matches=path)
    match_features.main(match_features.confs["NN-ratio"], reversed_pairs, features, matches=path, overwrite=True)
    with h5py.File(path, "r") as fd:
        assert names_to_pair(q, r) not in fd and names_to_pair(r, q) in fd
    m_rev, _ = read_matches(path, q, r)
    assert len(m_rev) > 40


def test_match_features_by_name_and_export_dir(dataset, features, pairs):
    path = match_features.main(match_features.confs["NN-mutual"], pairs, features.stem, export_dir=features.parent)
    assert path == features.parent / f"{features.stem}_matches-NN-mutual_{pairs.stem}.h5" and path.is_file()
    with pytest.raises(ValueError, match="matches"):
        match_features.main(match_features.confs["NN-mutual"], pairs, features)


def test_match_features_errors(dataset, features, tmp_path):
    _, db, queries = dataset
    conf = match_features.confs["NN-mutual"]
    unknown = tmp_path / "unknown.txt"
    write_pairs(unknown, [(queries[0], "db/not-there.png")])
    with pytest.raises(KeyError, match=f"db/not-there.png.*{features.name}"):
        match_features.main(conf, unknown, features, matches=tmp_path / "m.h5")
    empty = tmp_path / "empty.txt"
    empty.write_text("\n")
    with pytest.raises(ValueError, match="empty.txt"):
        match_features.main(conf, empty, features, matches=tmp_path / "m.h5")
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    good = tmp_path / "good.txt"
    write_pairs(good, [(queries[0], db[0])])
    with pytest.raises(FormatError, match="corrupt.h5"):
        match_features.main(conf, good, corrupt, matches=tmp_path / "m.h5")
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        match_features.main(conf, good, tmp_path / "missing.h5", matches=tmp_path / "m.h5")
    with pytest.raises(FileNotFoundError, match="nopairs.txt"):
        match_features.main(conf, tmp_path / "nopairs.txt", features, matches=tmp_path / "m.h5")


def test_extract_global_gem_reads_dense_maps_of_a_features_file(dataset, tmp_path):
    root, db, queries = dataset
    dense_conf = {**extract_features.confs["xfeat-dense"], "preprocessing": XFEAT["preprocessing"]}
    dense = extract_features.main(dense_conf, root, tmp_path, image_list=db + queries)
    from_file = extract_global.main(small_global_conf("gem"), root, tmp_path / "a", db_list=db, query_list=queries,
                                    local_features=dense)
    from_images = extract_global.main(small_global_conf("gem"), root, tmp_path / "b", db_list=db,
                                      query_list=queries)
    a, b = read_global(from_file, db + queries), read_global(from_images, db + queries)
    assert np.abs(a.astype(np.float32) - b.astype(np.float32)).max() < 0.02  # float16 maps vs float32
