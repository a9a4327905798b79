"""Shared test fixtures: the tiny dataset, the baseline on it and the build_virtual_db env, each built once a
session. A test that writes into one of them works on a copy (:func:`copy_outputs`), so that no test depends on
which ran before it."""

import shutil
from pathlib import Path

import pytest
import torch

from hloc_rendernet.datasets import synthetic as S
from hloc_rendernet.datasets.inloc import InLocDataset, parse_cutout_name
from pipelines.synthetic import SETTINGS

# The tiny preset's seed every module uses (one dataset generated a session; test_synthetic generates it once more
# to check that a seed gives the same bytes).
TINY_SEED = 3
# pipelines.synthetic's settings of the tiny preset (num_retrieved, resize_max): the session's baseline runs with them
TINY_SETTINGS = SETTINGS["tiny"]


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="also run the end-to-end checks marked slow (about three minutes more; CI runs them)")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: an end-to-end check of several steps (seconds to a minute each): "
                                       "run with --slow, as CI does")


def pytest_collection_modifyitems(config, items):
    """Without --slow the tests marked slow are deselected (a named one too), and the summary says so."""
    if config.getoption("--slow"):
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]
        config._slow_deselected = len(slow)


def pytest_collection_finish(session):
    """The GPU check's dry run starts in the background here when its test is selected (test_device_check)."""
    import test_device_check
    test_device_check.start_if_selected(session)


def pytest_sessionfinish(session):
    import test_device_check
    test_device_check.stop(session)


def pytest_terminal_summary(terminalreporter, config):
    n = getattr(config, "_slow_deselected", 0)
    if n:
        terminalreporter.write_line(f"{n} end-to-end tests marked slow were not run: add --slow to run them "
                                    f"(CI does).")


class TruePoses(InLocDataset):
    """The tiny dataset with the generator's exact cutout cameras and poses, every cutout posed: recovering them
    from XYZcut (what InLocDataset does; tested in test_datasets and test_pipeline) takes minutes for the 144
    cutouts on a shared 2-core machine."""

    def cutout_pose(self, name):
        p = parse_cutout_name(name)
        return S.cutout_camera("tiny"), S.cutout_pose(self.scan_alignment(name), p.yaw, p.pitch), 0.0

    def precompute_poses(self, names=None, num_workers=1):
        pass

    def posed_database_names(self, floors=None):
        return self.database_names(floors)


def copy_outputs(src: Path, dst: Path, pattern: str = "*") -> Path:
    """The files of a shared outputs folder matching pattern (not its sub-folders), copied into dst."""
    dst.mkdir(parents=True, exist_ok=True)
    for f in Path(src).glob(pattern):
        if f.is_file():
            shutil.copy2(f, dst / f.name)
    return dst


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One torch thread for the whole suite: on small inputs two are no faster, and with the other core busy
    (another job, a subprocess of a test) two threads wait on each other: one test took 14 x longer."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def tiny_dataset_of(tmp_path_factory):
    """tiny_dataset_of(seed): the tiny preset's dataset of a seed, generated once a session (several modules
    read it; no test writes into it: outputs and caches go to their own folders)."""
    made = {}

    def get(seed: int = TINY_SEED):
        if seed not in made:
            made[seed] = S.main(tmp_path_factory.mktemp(f"tiny-{seed}") / "dataset", preset="tiny", seed=seed)
        return made[seed]
    return get


@pytest.fixture(scope="session")
def tiny(tiny_dataset_of):
    """The tiny dataset of TINY_SEED."""
    return tiny_dataset_of(TINY_SEED)


@pytest.fixture(scope="session")
def tiny_baseline_of(tmp_path_factory, tiny):
    """tiny_baseline_of(backend): (the outputs folder, the :class:`pipelines.inloc.Baseline` returned) of
    pipelines.inloc.run on the tiny dataset (TINY_SETTINGS) with that backend ('auto': hloc's steps where hloc is
    installed, as the pipelines run by default), run once a session. Read only: a test that writes into it copies
    it first (copy_outputs). Our steps decode the queries exactly here, as hloc does, so that the backends' files
    agree (test_hloc_plugin); the default reduced JPEG decoding, which hloc lacks, is tested against the exact path
    in test_fast_decode."""
    from hloc_rendernet import backends, extract_features
    from pipelines import inloc as inloc_pipeline
    made = {}

    def get(backend: str = "auto"):
        backend = backends.resolve_backend(backend)
        if backend not in made:
            out = tmp_path_factory.mktemp(f"baseline-{backend}")
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                with pytest.MonkeyPatch.context() as mp:
                    mp.setitem(extract_features.DEFAULT_PREPROCESSING, "reduced_decode", False)
                    res = inloc_pipeline.run(tiny, out, backend=backend, **TINY_SETTINGS)
            finally:
                torch.set_num_threads(threads)
            made[backend] = (out, res)
        return made[backend]
    return get


@pytest.fixture(scope="session")
def env(tmp_path_factory, tiny):
    """test_build_virtual_db.build_env on the tiny dataset: read by several modules, built once."""
    from test_build_virtual_db import build_env
    return build_env(tmp_path_factory.mktemp("vdb"), tiny)
