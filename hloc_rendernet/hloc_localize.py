"""hloc's localize_inloc (the stock baseline) as the hloc backend's localize step, writing our files.

localize_inloc reads the InLoc files itself, with a fixed iPhone 7 query camera (f = 4032 * 28 / 36 px whatever
the image size, centred) and pycolmap's RANSAC unseeded. :func:`_hloc_localize` checks the query cameras first
(:func:`_inloc_camera_mismatch`), runs it with our RANSAC seed given to its pycolmap for the call only
(:class:`_SeededPycolmap`), converts its ``_logs.pkl`` to our ``_logs.json`` schema (:func:`_json_logs_from_inloc`),
and falls back to our localize where the camera does not hold or localize_inloc would crash.
Tested with hloc 1.5 (commit c13273b) and pycolmap 4.2.1.
"""

from __future__ import annotations

import contextlib
import json
import pickle
import types
from pathlib import Path

import numpy as np

from . import filenames, localize, logger, provenance
from .datasets.inloc import IPHONE7_FOCAL, InLocDataset
from .geometry import camera_matrix, rotmat_to_qvec
from .io import parse_retrieval

INLOC_FOCAL = IPHONE7_FOCAL  # localize_inloc's query focal, whatever the image size


def _inloc_camera_mismatch(dataset, queries: list[str]) -> str | None:
    """The first query whose camera is not localize_inloc's (f = 3136 px, centred), as a message."""
    for q in queries:
        camera = dataset.query_camera(q)
        w, h = camera["width"], camera["height"]
        expected = np.array([[INLOC_FOCAL, 0, w / 2], [0, INLOC_FOCAL, h / 2], [0, 0, 1]])
        try:
            K = camera_matrix(camera)
        except ValueError:
            return f"query {q} has a {camera['model']} camera"
        if not np.allclose(K, expected, rtol=0, atol=1e-3):
            return f"query {q} has the camera {camera['model']} {camera['params']}, not f = {INLOC_FOCAL:.1f} centred"
    return None


def _json_logs_from_inloc(pkl_path: Path, results: Path, conf: dict):
    """``{results}_logs.json`` in our schema (per query: success, inliers, matches, pose) from hloc's pickle."""
    with open(pkl_path, "rb") as f:
        logs = pickle.load(f)
    out = {"backend": "hloc.localize_inloc", "features": str(logs["features"]), "matches": str(logs["matches"]),
           "retrieval": str(logs["retrieval"]), "conf": conf, "loc": {}}
    for q, log in logs["loc"].items():
        ret = log["PnP_ret"]
        inliers = np.asarray(ret["inlier_mask"], bool)
        per_view = np.bincount(np.asarray(log["indices_db"], int)[inliers], minlength=len(log["db"]))
        T = np.eye(4)
        T[:3] = ret["cam_from_world"].matrix()
        out["loc"][q] = {"success": True, "num_inliers": int(ret["num_inliers"]),
                         "num_matches": int(log["num_matches"]),
                         "num_correspondences": int(len(inliers)), "camera": ret["cfg"],
                         "retrieved": [{"name": n, "inliers": int(k)} for n, k in zip(log["db"], per_view)],
                         "qvec": rotmat_to_qvec(T[:3, :3]).tolist(), "tvec": T[:3, 3].tolist()}
    filenames.logs(results).write_text(json.dumps(out, indent=1))


class _SeededPycolmap(types.ModuleType):
    """pycolmap, except that AbsolutePoseEstimationOptions() comes with a RANSAC seed."""

    def __init__(self, pycolmap, seed: int):
        super().__init__("pycolmap")
        self._pycolmap, self._seed = pycolmap, seed

    def __getattr__(self, name):
        return getattr(self._pycolmap, name)

    def AbsolutePoseEstimationOptions(self, *args, **kwargs):  # noqa: N802 - pycolmap's name
        options = self._pycolmap.AbsolutePoseEstimationOptions(*args, **kwargs)
        options.ransac.random_seed = self._seed
        return options


@contextlib.contextmanager
def seeded_ransac(seed: int | None = 0):
    """Within the block, hloc's localize_inloc runs pycolmap's RANSAC seeded with ``seed`` (None: unseeded, as
    hloc leaves it): ``with seeded_ransac(0): localize_inloc.main(...)``."""
    from hloc import localize_inloc
    stock = localize_inloc.pycolmap
    if seed is not None:
        localize_inloc.pycolmap = _SeededPycolmap(stock, seed)
    try:
        yield
    finally:
        localize_inloc.pycolmap = stock


def _carry(paths: list[Path], record: dict) -> bool:
    """Whether every one of ``paths`` exists and carries ``record`` (provenance)."""
    return all(p.exists() and provenance.same(provenance.read_record(p) or {}, record) for p in paths)


def _hloc_localize(dataset_dir, retrieval, features, matches, results, skip_matches=None, dataset=None, conf=None,
                   overwrite=False):
    """hloc's localize_inloc (the stock baseline), which reads the InLoc files itself; it writes
    ``{results}_logs.pkl`` and, converted, ``{results}_logs.json``. skip_matches defaults to ours (10).

    localize_inloc leaves pycolmap's RANSAC unseeded, so that its poses change from run to run (by
    metres on queries with few inliers); it runs here with our conf's ``ransac_seed`` (0) given to
    pycolmap, as our localize does (``conf={"ransac_seed": None}``: unseeded, as in hloc).

    Falls back to our localize (with a warning) where localize_inloc would be wrong or crash: a query
    camera other than its fixed iPhone 7 one, or a query it cannot localize (no retrieved view with
    skip_matches matches, PnP failure, a keypoint on the image border). Files of an earlier run of the same
    conf and inputs, localize_inloc's or the fallback's, are reused (as our localize reuses its own)."""
    from hloc import localize_inloc
    conf = {**localize.confs["inloc"], **(conf or {})}
    if skip_matches is None:
        skip_matches = conf["skip_matches"]
    if dataset is None:
        dataset = InLocDataset(dataset_dir)
    localize.check_inputs(retrieval, features, matches)
    rec = localize.record(getattr(dataset, "root", dataset_dir), retrieval, features, matches,
                          {**conf, "skip_matches": skip_matches}, backend="hloc")
    written = [Path(results), filenames.logs(results), filenames.logs(results, "pkl")]
    own = localize.record(getattr(dataset, "root", dataset_dir), retrieval, features, matches,
                          {**conf, "skip_matches": skip_matches})  # what the fallback below records
    if not overwrite and not written[2].exists() and _carry(written[:2], own):
        # an earlier run of these inputs fell back to our localize, which reuses its files itself
        return localize.main(dataset_dir, retrieval, features, matches, results, skip_matches, conf=conf,
                             dataset=dataset)
    if provenance.prepare_all(written, rec, overwrite, "results file") == "reuse":
        logger.info("Reusing %s and its logs (localize_inloc on the same conf and inputs; pass overwrite to "
                    "localize again).", results)
        return Path(results)
    reason = _inloc_camera_mismatch(dataset, list(parse_retrieval(retrieval)))
    if reason is None:
        try:
            with seeded_ransac(conf["ransac_seed"]):
                localize_inloc.main(Path(dataset_dir), Path(retrieval), Path(features), Path(matches), Path(results),
                                    skip_matches=skip_matches)
        except (AssertionError, TypeError, ValueError) as e:  # its failures on one query (see the docstring)
            reason = f"localize_inloc failed ({type(e).__name__}: {e})"
    if reason is not None:
        logger.warning("Stock localize_inloc not used: %s. Localizing with hloc_rendernet.localize instead.", reason)
        for p in written:  # absent or removed above: what is there now localize_inloc wrote before failing
            if p.exists():
                p.unlink()
        return localize.main(dataset_dir, retrieval, features, matches, results, skip_matches, conf=conf,
                             dataset=dataset, overwrite=overwrite)
    _json_logs_from_inloc(filenames.logs(results, "pkl"), Path(results),
                          {"skip_matches": skip_matches, "ransac_seed": conf["ransac_seed"]})
    for p in written:
        provenance.write_record(p, rec)
    return Path(results)
