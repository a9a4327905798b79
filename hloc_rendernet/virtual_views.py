"""Virtual viewpoints: the RenderNet paper's InLoc sampling, poses from a file, and validity.

Sampling (the paper's InLoc scheme, :func:`sample_poses`)
    Around each scan position the camera centre moves horizontally (world z up, height unchanged) by a
    distance ``d`` to four places, ``front``, ``back``, ``left`` and ``right``, and at each place the camera
    takes 12 yaws every 30 degrees at pitch 0. Directions and yaws are relative to the scan's **yaw-0
    direction**: the viewing direction of its ``yaw 0`` cutout projected onto the horizontal plane (the scan
    frame's x axis on our generated buildings; on the real InLoc whatever the cutouts call yaw 0), ``left`` is
    +90 degrees counter-clockwise seen from above (``geometry.look_at_rotation``'s convention), ``back`` +180,
    ``right`` +270. The virtual cameras are level in the world (pitch 0 about the world z axis, no roll), with
    the camera of the scan's cutouts unless a ``camera`` is given. ``d`` is set per floor in
    ``confs/virtual_views.yaml`` (the paper: 5 m on DUC1, 2.5 m on DUC2; ours are scaled to the generated
    buildings). A direction ``center`` (d = 0) is also accepted.

Names
    ``virtual/{FLOOR}/{SCAN}/{BUILDING}_virtual_{SCAN}_{direction}_{yaw}.jpg``, e.g.
    ``virtual/DUC1/024/DUC_virtual_024_front_150.jpg`` (yaw in degrees relative to the scan's yaw 0, as in
    the cutout names); ``_{yaw}_{pitch}`` when the pitch is not 0. The ``virtual/`` prefix lets them live in
    the same features.h5 / global-feats.h5 as the real views (docs/design.md, "The hloc contract").

A view is a dict ``{name, camera, cam_from_world (4 x 4), floor, scan}`` plus, when sampled here,
``direction``, ``yaw``, ``pitch``, ``distance`` and ``center`` (3,).

Poses from a file (:func:`poses_from_file`, :func:`write_poses_file`)
    Text: one view per line, ``name qw qx qy qz tx ty tz [MODEL WIDTH HEIGHT PARAMS...]`` (the results format,
    cam_from_world, optionally followed by the camera as in hloc's ``queries_with_intrinsics.txt``); lines
    without a camera take the ``camera`` argument. ``#`` starts a comment. JSON (``.json`` or a file starting
    with ``[`` / ``{``): a list of ``{"name", "camera": {model, width, height, params}, "cam_from_world": 4 x 4}``
    (or ``"qvec"`` + ``"tvec"``; optional ``"floor"``, ``"scan"``), or ``{"camera": default, "views": [...]}``.
    Names without the ``virtual/`` prefix get it; floor and scan come from ``virtual/FLOOR/SCAN/...`` names.

Validity (:func:`is_valid`, :func:`check_view`, :func:`filter_valid`)
    A view is kept when (1) ``coverage(view) >= min_coverage``: the fraction of it covered by projected
    points; ``coverage`` is any callable (the renderer's mask can plug in), by default
    :class:`ProjectedCoverage`: the world XYZ of the k nearest database cutouts (by centre distance and
    viewing direction), subsampled, z-buffered into cells of the view; and (2) its centre is in free space
    (:class:`FreeSpace`): the ray from the nearest scan centre toward the virtual centre, read in the scan's
    cutout whose image contains that direction (the most central one), must reach a surface farther than the
    distance plus ``free_space_margin`` (the minimum over a small window of XYZcut pixels around the ray, to
    be conservative at door frames). A ray that hits nothing scanned (NaN: a window, the outside) is not free.

The dataset is duck-typed: anything with ``floors()``, ``scans(floor)``, ``database_names(floors)``,
``cutout_pose(name) -> (camera, cam_from_world, rmse)`` and ``world_xyz(name)`` (as :class:`InLocDataset`),
with InLoc cutout names.
"""

from __future__ import annotations

import argparse
import copy
import json
from collections import OrderedDict, defaultdict
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from . import logger
from .datasets.inloc import parse_cutout_name
from .geometry import (SUPPORTED_MODELS, camera_center, camera_matrix, look_at_rotation, pose_matrix,
                       qvec_to_rotmat, rotmat_to_qvec, view_distance)
from .conf import merge_conf
from .io import VIRTUAL_PREFIX, FormatError, camera_model_params

DIRECTIONS = {"front": 0.0, "left": 90.0, "back": 180.0, "right": 270.0, "center": None}
CONF_PATH = Path(__file__).resolve().parents[1] / "confs" / "virtual_views.yaml"

default_conf = {
    "distance": 2.0,                 # d (m): horizontal offset from the scan centre
    "directions": ["front", "back", "left", "right"],
    "yaws": list(range(0, 360, 30)),  # degrees, relative to the scan's yaw 0
    "pitch": 0,                      # degrees
    "camera": None,                  # None: the camera of the scan's cutouts
    # validity
    "min_coverage": 0.5,             # fraction of the view's cells hit by projected points
    "free_space_margin": 0.3,        # m beyond the virtual centre that must be free
    "free_space_window": 1,          # half-size (in subsampled XYZ pixels) of the window read on the ray
    "coverage_k": 6,                 # nearest database cutouts projected
    "coverage_stride": 4,            # subsampling of their XYZ (pixels)
    "coverage_cell": 8,              # cell size (pixels of the view) of the coverage grid (1/8, like F_p)
    "coverage_angle_weight": 2.0,    # m per unit of (1 - cos) between viewing directions, to rank cutouts
    "coverage_min_depth": 0.1,       # m: points closer than this to the camera are ignored
    "cache_size": 256,               # subsampled XYZ maps kept in memory
    "floors": {},                    # per-floor overrides, e.g. {"DUC1": {"distance": 2.0}}
}


# ---------------------------------------------------------------------------------------------
# Confs


def load_conf(path: Optional[Path] = None, overrides: Optional[dict] = None) -> dict:
    """default_conf, updated by a YAML file (default: confs/virtual_views.yaml where it exists) and a dict."""
    conf = copy.deepcopy(default_conf)
    path = CONF_PATH if path is None and CONF_PATH.is_file() else path
    if path is not None:
        import yaml
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"virtual views conf not found: {path}")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise FormatError(f"{path}: expected a mapping of conf keys, got {type(data).__name__}")
        conf = _merge(conf, data, str(path))
    return _merge(conf, overrides or {}, "overrides")


def _merge(conf: dict, new: dict, where: str) -> dict:
    """conf updated by new; a floor's section keeps only its own values (floor_conf puts them over the top level)."""
    flat = {k: v for k, v in default_conf.items() if k != "floors"}
    out = merge_conf({**conf, "floors": {}}, {k: v for k, v in new.items() if k != "floors"}, where)
    floors = {f: dict(v) for f, v in conf.get("floors", {}).items()}
    for floor, fconf in (new.get("floors") or {}).items():
        merge_conf(flat, fconf or {}, f"{where}: floors.{floor}")  # its keys checked
        floors.setdefault(floor, {}).update(fconf or {})
    out["floors"] = floors
    return out


def resolve_conf(conf: Optional[dict] = None) -> dict:
    """None: :func:`load_conf` (confs/virtual_views.yaml where it exists); a dict: merged over
    :data:`default_conf` only (not over the YAML file, whose per-floor values would override it)."""
    if conf is None:
        return load_conf()
    if isinstance(conf, dict) and not set(default_conf) - set(conf):
        return conf
    return _merge(copy.deepcopy(default_conf), conf, "conf")


def floor_conf(conf: Optional[dict], floor: Optional[str]) -> dict:
    """The conf of one floor: the top level updated by ``floors[floor]``."""
    conf = resolve_conf(conf)
    return {**{k: v for k, v in conf.items() if k != "floors"}, **conf["floors"].get(floor, {})}


# ---------------------------------------------------------------------------------------------
# Sampling


def virtual_name(floor: str, scan: str, direction: str, yaw: float, pitch: float = 0.0, building: str = "DUC") -> str:
    """``virtual/FLOOR/SCAN/BUILDING_virtual_SCAN_direction_yaw[_pitch].jpg``."""
    tail = f"{_fmt_angle(yaw)}" + ("" if pitch == 0 else f"_{_fmt_angle(pitch)}")
    return f"{VIRTUAL_PREFIX}{floor}/{scan}/{building}_virtual_{scan}_{direction}_{tail}.jpg"


def _fmt_angle(a: float) -> str:
    return str(int(round(a))) if abs(a - round(a)) < 1e-9 else f"{a:g}"


def virtual_pose(center, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """cam_from_world (4 x 4) of a level camera at ``center`` (3,) looking at world yaw / pitch (degrees)."""
    R = look_at_rotation(yaw_deg, pitch_deg)
    return pose_matrix(R, -R @ np.asarray(center, np.float64))


def horizontal_yaw(cam_from_world: np.ndarray) -> float:
    """World yaw (degrees) of a camera's viewing direction projected onto the horizontal plane."""
    forward = cam_from_world[2, :3]  # third row of R: the optical axis in the world
    return float(np.degrees(np.arctan2(forward[1], forward[0])))


def _dataset_floors(dataset, floors) -> list[str]:
    if floors is None:
        return list(dataset.floors())
    return [floors] if isinstance(floors, str) else list(floors)


def posed_names(dataset, floors=None) -> list[str]:
    """Database names with a recoverable pose (``posed_database_names`` where the dataset has it)."""
    return getattr(dataset, "posed_database_names", dataset.database_names)(floors)


def scan_frames(dataset, floors=None) -> list[dict]:
    """Per scan: ``floor, scan, building, center (3,), yaw0 (world yaw of its yaw-0 direction, degrees),
    camera`` (of its yaw-0, pitch-0 cutout, or the first one), ``cutouts`` (names)."""
    frames = []
    for floor in _dataset_floors(dataset, floors):
        by_scan = defaultdict(list)
        for name in posed_names(dataset, [floor]):
            by_scan[parse_cutout_name(name).scan].append(name)
        for scan, names in sorted(by_scan.items()):
            parsed = [parse_cutout_name(n) for n in names]
            # the reference cutout: yaw 0 at pitch 0 if there is one, else the smallest |pitch| then yaw
            ref = min(range(len(names)), key=lambda i: (abs(parsed[i].pitch), parsed[i].yaw != 0, parsed[i].yaw))
            camera, T, _ = dataset.cutout_pose(names[ref])
            yaw0 = horizontal_yaw(T) - parsed[ref].yaw
            if abs(parsed[ref].pitch) >= 90:
                raise ValueError(f"scan {floor}/{scan}: no cutout with a horizontal viewing direction")
            frames.append({"floor": floor, "scan": scan, "building": parsed[ref].building,
                           "center": camera_center(T), "yaw0": float(yaw0), "camera": dict(camera),
                           "cutouts": list(names)})
    return frames


def sample_poses(dataset, floors=None, conf: Optional[dict] = None) -> list[dict]:
    """Virtual views of the paper's InLoc scheme around every scan of ``floors`` (default: all).

    conf: see :data:`default_conf` and :func:`resolve_conf` (None: confs/virtual_views.yaml; ``floors`` holds
        per-floor overrides such as the distance).
    Returns a list of views ``{name, camera, cam_from_world, floor, scan, direction, yaw, pitch, distance,
    center}``, ordered by floor, scan, direction, yaw.
    """
    conf = resolve_conf(conf)
    views = []
    for frame in scan_frames(dataset, floors):
        c = floor_conf(conf, frame["floor"])
        camera = dict(c["camera"]) if c["camera"] is not None else frame["camera"]
        _check_camera(camera, f"virtual views conf of floor {frame['floor']}")
        for direction in c["directions"]:
            if direction not in DIRECTIONS:
                raise ValueError(f"unknown virtual view direction {direction!r} (known: {sorted(DIRECTIONS)})")
            offset = DIRECTIONS[direction]
            dist = 0.0 if offset is None else float(c["distance"])
            a = np.radians(frame["yaw0"] + (offset or 0.0))
            center = frame["center"] + dist * np.array([np.cos(a), np.sin(a), 0.0])
            for yaw in c["yaws"]:
                views.append({
                    "name": virtual_name(frame["floor"], frame["scan"], direction, yaw, c["pitch"], frame["building"]),
                    "camera": dict(camera),
                    "cam_from_world": virtual_pose(center, frame["yaw0"] + yaw, c["pitch"]),
                    "floor": frame["floor"], "scan": frame["scan"], "direction": direction,
                    "yaw": float(yaw), "pitch": float(c["pitch"]), "distance": dist, "center": center,
                })
    logger.info("Sampled %d virtual views around %d scans.", len(views), len({(v["floor"], v["scan"]) for v in views}))
    return views


# ---------------------------------------------------------------------------------------------
# Poses from a file


def _check_camera(camera, where: str) -> dict:
    if not isinstance(camera, dict) or not {"model", "width", "height", "params"} <= set(camera):
        raise FormatError(f"{where}: a camera must be a dict with model, width, height, params; got {camera!r}")
    model = camera["model"]
    if model not in SUPPORTED_MODELS:
        raise FormatError(f"{where}: camera model {model!r} is not supported (expected one of {SUPPORTED_MODELS})")
    try:
        width, height = int(camera["width"]), int(camera["height"])
        params = [float(p) for p in camera["params"]]
    except (TypeError, ValueError) as e:
        raise FormatError(f"{where}: non-numeric camera size or parameters: {camera!r}") from e
    if width <= 0 or height <= 0 or width != float(camera["width"]) or height != float(camera["height"]):
        raise FormatError(f"{where}: camera size must be positive integers, got {camera['width']} x {camera['height']}")
    num_params = len(camera_model_params(model))  # pycolmap's table of COLMAP's models
    if len(params) != num_params or not np.isfinite(params).all() or params[0] <= 0:
        raise FormatError(f"{where}: camera {model} needs {num_params} finite parameters "
                          f"(positive focal first), got {camera['params']}")
    return {"model": model, "width": width, "height": height, "params": params}


def _view_from(name: str, camera: dict, T: np.ndarray, floor=None, scan=None) -> dict:
    if not name.startswith(VIRTUAL_PREFIX):
        name = VIRTUAL_PREFIX + name
    parts = name.split("/")
    if floor is None and len(parts) >= 4:
        floor = parts[1]
    if scan is None and len(parts) >= 4:
        scan = parts[2]
    return {"name": name, "camera": camera, "cam_from_world": T, "floor": floor, "scan": scan}


def _pose_from(q, t, where: str) -> np.ndarray:
    q, t = np.asarray(q, np.float64), np.asarray(t, np.float64)
    if q.shape != (4,) or t.shape != (3,) or not (np.isfinite(q).all() and np.isfinite(t).all()):
        raise FormatError(f"{where}: expected a quaternion (4) and a translation (3) of finite numbers")
    if np.linalg.norm(q) < 1e-8:
        raise FormatError(f"{where}: zero quaternion")
    return pose_matrix(qvec_to_rotmat(q / np.linalg.norm(q)), t)


def poses_from_file(path, camera: Optional[dict] = None) -> list[dict]:
    """Views from a text or JSON poses file (format in the module docstring); FormatError naming file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"virtual poses file not found: {path}")
    text = path.read_text()
    if camera is not None:
        camera = _check_camera(camera, f"{path}: the camera argument")
    if path.suffix.lower() == ".json" or text.lstrip()[:1] in ("[", "{"):
        views = _poses_from_json(path, text, camera)
    else:
        views = []
        for i, line in enumerate(text.splitlines()):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            where = f"{path}:{i + 1}"
            parts = line.split()
            if len(parts) < 8:
                raise FormatError(f"{where}: expected 'name qw qx qy qz tx ty tz [MODEL WIDTH HEIGHT PARAMS...]', "
                                  f"got {len(parts)} fields")
            try:
                vals = [float(x) for x in parts[1:8]]
            except ValueError as e:
                raise FormatError(f"{where}: non-numeric pose: {line!r}") from e
            T = _pose_from(vals[:4], vals[4:], where)
            if len(parts) > 8:
                if len(parts) < 12:
                    raise FormatError(f"{where}: a camera needs 'MODEL WIDTH HEIGHT PARAMS...', got {parts[8:]}")
                try:
                    cam = {"model": parts[8], "width": int(parts[9]), "height": int(parts[10]),
                           "params": [float(x) for x in parts[11:]]}
                except ValueError as e:
                    raise FormatError(f"{where}: non-numeric camera size or parameters: {parts[8:]}") from e
                cam = _check_camera(cam, where)
            elif camera is None:
                raise FormatError(f"{where}: no camera on the line and no default camera was given")
            else:
                cam = dict(camera)
            views.append(_view_from(parts[0], cam, T))
    seen = set()
    for v in views:
        if v["name"] in seen:
            raise FormatError(f"{path}: the view {v['name']} appears twice")
        seen.add(v["name"])
    logger.info("Read %d virtual view poses from %s.", len(views), path)
    return views


def _poses_from_json(path: Path, text: str, camera: Optional[dict]) -> list[dict]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}:{e.lineno}: not valid JSON: {e.msg} (column {e.colno})") from e
    if isinstance(data, dict):
        if "views" not in data:
            raise FormatError(f"{path}: a JSON object needs a 'views' list")
        if data.get("camera") is not None:
            camera = _check_camera(data["camera"], f"{path}: camera")
        data = data["views"]
    if not isinstance(data, list):
        raise FormatError(f"{path}: expected a list of views, got {type(data).__name__}")
    views = []
    for i, item in enumerate(data):
        where = f"{path}: views[{i}]"
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise FormatError(f"{where}: each view needs a 'name' string")
        where = f"{where} ({item['name']})"
        cam = item.get("camera", camera)
        if cam is None:
            raise FormatError(f"{where}: no camera and no default camera")
        cam = _check_camera(cam, where)
        if "cam_from_world" in item:
            try:
                T = np.asarray(item["cam_from_world"], np.float64)
            except (TypeError, ValueError) as e:
                raise FormatError(f"{where}: cam_from_world is not a 4 x 4 matrix of numbers") from e
            if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]) or \
                    not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5) or np.linalg.det(T[:3, :3]) < 0:
                raise FormatError(f"{where}: cam_from_world must be a rigid 4 x 4 transform")
        elif "qvec" in item and "tvec" in item:
            try:
                T = _pose_from(item["qvec"], item["tvec"], where)
            except (TypeError, ValueError) as e:
                if isinstance(e, FormatError):
                    raise
                raise FormatError(f"{where}: qvec / tvec are not numbers") from e
        else:
            raise FormatError(f"{where}: needs 'cam_from_world' (4 x 4) or 'qvec' and 'tvec'")
        views.append(_view_from(item["name"], cam, T, item.get("floor"), item.get("scan")))
    return views


def write_poses_file(path, views: Iterable[dict]) -> Path:
    """Write views as text (``name q t MODEL W H params``) or, for a ``.json`` path, as JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    views = list(views)
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps([{"name": v["name"], "camera": v["camera"],
                                     "cam_from_world": np.asarray(v["cam_from_world"]).tolist(),
                                     "floor": v.get("floor"), "scan": v.get("scan")} for v in views], indent=1))
        return path
    lines = []
    for v in views:
        T, cam = np.asarray(v["cam_from_world"]), v["camera"]
        vals = [*rotmat_to_qvec(T[:3, :3]), *T[:3, 3]]
        lines.append(" ".join([v["name"], *(f"{x:.17g}" for x in vals), cam["model"], str(cam["width"]),
                               str(cam["height"]), *(f"{p:.17g}" for p in cam["params"])]))
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


# ---------------------------------------------------------------------------------------------
# The database geometry


class DatabaseGeometry:
    """Cameras, poses and subsampled world XYZ of the database cutouts of a dataset (per floor, lazily)."""

    def __init__(self, dataset, stride: int = 4, cache_size: int = 256):
        self.dataset, self.stride, self.cache_size = dataset, int(stride), int(cache_size)
        self._floors: dict[str, dict] = {}
        self._xyz: OrderedDict[str, np.ndarray] = OrderedDict()

    def floor(self, floor: str) -> dict:
        """``names, scans, centers (N, 3), forward (N, 3), cameras, poses, scan_names, scan_centers (S, 3)``."""
        if floor not in self._floors:
            names = posed_names(self.dataset, [floor])
            cams, poses = [], []
            for n in names:
                cam, T, _ = self.dataset.cutout_pose(n)
                cams.append(cam)
                poses.append(np.asarray(T, np.float64))
            poses = np.stack(poses) if poses else np.zeros((0, 4, 4))
            scans = np.array([parse_cutout_name(n).scan for n in names])
            centers = np.stack([camera_center(T) for T in poses]) if len(poses) else np.zeros((0, 3))
            scan_names = sorted(set(scans.tolist()))
            scan_centers = np.stack([centers[scans == s].mean(0) for s in scan_names]) if scan_names \
                else np.zeros((0, 3))
            self._floors[floor] = {"names": names, "scans": scans, "centers": centers, "forward": poses[:, 2, :3],
                                   "cameras": cams, "poses": poses, "scan_names": scan_names,
                                   "scan_centers": scan_centers}
        return self._floors[floor]

    def floor_of(self, view: dict) -> str:
        if view.get("floor") is not None:
            return view["floor"]
        c = camera_center(np.asarray(view["cam_from_world"]))
        best = min(self.dataset.floors(), key=lambda f: np.linalg.norm(self.floor(f)["scan_centers"] - c,
                                                                       axis=1).min(initial=np.inf))
        return best

    def xyz(self, name: str) -> np.ndarray:
        """World XYZ of a cutout subsampled by ``stride`` (h, w, 3) float64 (pixel (u, v) of the grid is
        pixel (stride u, stride v) of the cutout), NaN where missing; LRU-cached."""
        if name in self._xyz:
            self._xyz.move_to_end(name)
            return self._xyz[name]
        xyz = np.asarray(self.dataset.world_xyz(name))[::self.stride, ::self.stride].copy()
        self._xyz[name] = xyz
        while len(self._xyz) > self.cache_size:
            self._xyz.popitem(last=False)
        return xyz

    def nearest_cutouts(self, view: dict, k: int, angle_weight: float = 2.0) -> list[str]:
        """The k cutouts of the view's floor nearest by ``|c - c_view| + angle_weight (1 - cos)`` of the axes."""
        f = self.floor(self.floor_of(view))
        T = np.asarray(view["cam_from_world"])
        score = view_distance(f["centers"], f["forward"], camera_center(T), T[2, :3], angle_weight)
        return [f["names"][i] for i in np.argsort(score, kind="stable")[:k]]


def _project_cells(points: np.ndarray, camera: dict, T: np.ndarray, cell: int, min_depth: float):
    """z-buffer of world points (N, 3) into cells of ``cell`` pixels: (h, w) nearest depth, inf where empty."""
    K = camera_matrix(camera)
    W, H = int(camera["width"]), int(camera["height"])
    w, h = -(-W // cell), -(-H // cell)
    p = points[np.isfinite(points).all(1)] @ T[:3, :3].T + T[:3, 3]
    p = p[p[:, 2] > min_depth]
    uv = p[:, :2] / p[:, 2:] * np.diag(K)[:2] + K[:2, 2]  # COLMAP convention: the image spans [0, W) x [0, H)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    uv, z = uv[inside], p[inside, 2]
    idx = (uv[:, 1] // cell).astype(np.int64) * w + (uv[:, 0] // cell).astype(np.int64)
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, idx, z)
    return depth.reshape(h, w)


class ProjectedCoverage:
    """Default ``coverage(view) -> fraction``: world XYZ of the k nearest cutouts (subsampled) z-buffered into
    ``cell``-pixel cells of the view; the fraction of cells that receive a point in front of the camera."""

    def __init__(self, geometry: DatabaseGeometry, k: int = 6, cell: int = 8, angle_weight: float = 2.0,
                 min_depth: float = 0.1):
        self.geometry, self.k, self.cell, self.angle_weight, self.min_depth = geometry, k, cell, angle_weight, min_depth

    def depth(self, view: dict) -> np.ndarray:
        """Coarse z-buffer depth of the view (ceil(H / cell), ceil(W / cell)), inf where nothing projects."""
        names = self.geometry.nearest_cutouts(view, self.k, self.angle_weight)
        points = np.concatenate([self.geometry.xyz(n).reshape(-1, 3) for n in names]) if names else np.zeros((0, 3))
        return _project_cells(points, view["camera"], np.asarray(view["cam_from_world"]), self.cell, self.min_depth)

    def __call__(self, view: dict) -> float:
        return float(np.isfinite(self.depth(view)).mean())


class FreeSpace:
    """Default free-space test ``free_space(view) -> dict(free, clearance, distance, scan, reason)``.

    The ray from the nearest scan centre toward the virtual centre, read in the scan's most central cutout
    that contains its direction, must hit the scanned surface farther than ``distance + margin`` (the nearest
    point in a ``(2 window + 1)^2`` window of the subsampled XYZ around the ray).
    """

    def __init__(self, geometry: DatabaseGeometry, margin: float = 0.3, window: int = 1):
        self.geometry, self.margin, self.window = geometry, float(margin), int(window)

    def __call__(self, view: dict) -> dict:
        g = self.geometry
        f = g.floor(g.floor_of(view))
        v = camera_center(np.asarray(view["cam_from_world"]))
        if not len(f["scan_centers"]):
            return {"free": False, "clearance": np.nan, "distance": np.nan, "scan": None,
                    "reason": "no scan on the floor"}
        d_all = np.linalg.norm(f["scan_centers"] - v, axis=1)
        s = int(np.argmin(d_all))
        scan, c, dist = f["scan_names"][s], f["scan_centers"][s], float(d_all[s])
        out = {"scan": scan, "distance": dist}
        if dist < 1e-6:
            return {**out, "free": True, "clearance": np.inf, "reason": "at the scan centre"}
        u = (v - c) / dist
        best, best_z = None, 0.0
        for i in np.flatnonzero(f["scans"] == scan):
            T, cam = f["poses"][i], f["cameras"][i]
            d = T[:3, :3] @ u
            if d[2] <= best_z:
                continue
            K = camera_matrix(cam)
            uv = d[:2] / d[2] * np.diag(K)[:2] + K[:2, 2]  # COLMAP convention (pixel corners)
            if 0 <= uv[0] < cam["width"] and 0 <= uv[1] < cam["height"]:
                best, best_z, best_uv = i, d[2], uv
        if best is None:
            return {**out, "free": False, "clearance": np.nan,
                    "reason": f"no cutout of scan {scan} contains the direction to the virtual centre"}
        xyz = g.xyz(f["names"][best])
        col, row = int(best_uv[0] // g.stride), int(best_uv[1] // g.stride)
        r = self.window
        patch = xyz[max(row - r, 0):row + r + 1, max(col - r, 0):col + r + 1].reshape(-1, 3)
        patch = patch[np.isfinite(patch).all(1)]
        if not len(patch):
            return {**out, "free": False, "clearance": np.nan,
                    "reason": f"nothing scanned toward the virtual centre in {f['names'][best]} (window or outside)"}
        clearance = float(np.linalg.norm(patch - c, axis=1).min())
        free = clearance > dist + self.margin
        reason = "free" if free else (f"blocked: a surface {clearance:.2f} m from scan {scan} toward the virtual "
                                      f"centre, which is {dist:.2f} m away (+ {self.margin:.2f} m margin)")
        return {**out, "free": free, "clearance": clearance, "reason": reason}


class ViewValidator:
    """Holds the coverage and free-space callables (defaults built from the dataset) and the conf."""

    def __init__(self, dataset=None, conf: Optional[dict] = None, coverage: Optional[Callable] = None,
                 free_space: Optional[Callable] = None):
        self.conf = resolve_conf(conf)
        c = self.conf
        if (coverage is None or free_space is None) and dataset is None:
            raise ValueError("ViewValidator: give a dataset, or both coverage and free_space callables")
        self.geometry = None if dataset is None else DatabaseGeometry(dataset, c["coverage_stride"], c["cache_size"])
        self.coverage = coverage or ProjectedCoverage(self.geometry, c["coverage_k"], c["coverage_cell"],
                                                      c["coverage_angle_weight"], c["coverage_min_depth"])
        self._free_space = free_space

    def free_space(self, view: dict):
        if self._free_space is not None:
            return self._free_space(view)
        fc = floor_conf(self.conf, self.geometry.floor_of(view))
        return FreeSpace(self.geometry, fc["free_space_margin"], fc["free_space_window"])(view)

    def check(self, view: dict) -> dict:
        """``{name, floor, valid, free, coverage, clearance, reason}`` of one view (coverage skipped when the
        centre is not free)."""
        fc = floor_conf(self.conf, view.get("floor"))
        fs = self.free_space(view)
        fs = fs if isinstance(fs, dict) else {"free": bool(fs), "reason": "free" if fs else "not in free space"}
        out = {"name": view["name"], "floor": view.get("floor"), "free": bool(fs["free"]),
               "clearance": fs.get("clearance"), "coverage": None}
        if not out["free"]:
            return {**out, "valid": False, "reason": fs.get("reason", "not in free space")}
        cov = float(self.coverage(view))
        out["coverage"] = cov
        if cov < fc["min_coverage"]:
            return {**out, "valid": False, "reason": f"coverage {cov:.2f} < {fc['min_coverage']}"}
        return {**out, "valid": True, "reason": "valid"}


def check_view(view: dict, dataset=None, conf: Optional[dict] = None, coverage=None, free_space=None) -> dict:
    """Validity of one view with its reasons (see :meth:`ViewValidator.check`)."""
    return ViewValidator(dataset, conf, coverage, free_space).check(view)


def is_valid(view: dict, dataset=None, conf: Optional[dict] = None, coverage=None, free_space=None) -> bool:
    """Whether a view is covered enough (``coverage(view) >= min_coverage``) and its centre is in free space.

    coverage: ``coverage(view) -> fraction`` (default :class:`ProjectedCoverage` over ``dataset``);
    free_space: ``free_space(view) -> bool or dict(free, ...)`` (default :class:`FreeSpace`).
    For many views use :func:`filter_valid` or a :class:`ViewValidator`, which cache the database geometry.
    """
    return check_view(view, dataset, conf, coverage, free_space)["valid"]


def filter_valid(views: Iterable[dict], dataset=None, conf: Optional[dict] = None, coverage=None,
                 free_space=None, validator: Optional[ViewValidator] = None,
                 known: Optional[dict] = None) -> tuple[list[dict], dict]:
    """(the valid views, a report) where the report is ``{"floors": {floor: {total, kept, fraction,
    not_free, low_coverage}}, "total", "kept", "fraction", "views": {name: check}}``; logged per floor.
    known: {name: check} of views validated before (their checks are taken as they are; the validator, which
    loads the database geometry, is built only for the others)."""
    known = known or {}
    kept, checks = [], {}
    floors = defaultdict(lambda: {"total": 0, "kept": 0, "not_free": 0, "low_coverage": 0})
    for view in views:
        if view["name"] in known:
            r = known[view["name"]]
        else:
            validator = validator or ViewValidator(dataset, conf, coverage, free_space)
            r = validator.check(view)
        checks[view["name"]] = r
        st = floors[str(view.get("floor"))]
        st["total"] += 1
        if r["valid"]:
            st["kept"] += 1
            kept.append(view)
        elif not r["free"]:
            st["not_free"] += 1
        else:
            st["low_coverage"] += 1
    for floor, st in sorted(floors.items()):
        st["fraction"] = st["kept"] / max(st["total"], 1)
        logger.info("Virtual views on %s: kept %d of %d (%.0f%%); %d not in free space, %d with too little "
                    "coverage.", floor, st["kept"], st["total"], 100 * st["fraction"], st["not_free"],
                    st["low_coverage"])
    total = sum(s["total"] for s in floors.values())
    report = {"floors": dict(floors), "total": total, "kept": len(kept), "fraction": len(kept) / max(total, 1),
              "views": checks}
    return kept, report


# ---------------------------------------------------------------------------------------------
# CLI


def main(dataset_dir: Path, output: Path, conf: Optional[dict] = None, floors=None, poses: Optional[Path] = None,
         cache_dir: Optional[Path] = None, validate: bool = True) -> Path:
    """Sample (or read) virtual views of an InLoc-layout dataset, keep the valid ones, write them to ``output``
    (text or .json, the :func:`poses_from_file` format) and the report next to it (``.report.json``)."""
    from .datasets.inloc import InLocDataset
    dataset = InLocDataset(dataset_dir, cache_dir=cache_dir)
    conf = resolve_conf(conf)
    views = poses_from_file(poses) if poses is not None else sample_poses(dataset, floors, conf)
    report = None
    if validate:
        views, report = filter_valid(views, dataset, conf)
    output = write_poses_file(output, views)
    if report is not None:
        summary = {k: v for k, v in report.items() if k != "views"}
        summary["rejected"] = {n: r["reason"] for n, r in report["views"].items() if not r["valid"]}
        Path(str(output) + ".report.json").write_text(json.dumps(summary, indent=1, default=float))
    return output


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--conf", type=Path, default=None, help="YAML (default: confs/virtual_views.yaml)")
    parser.add_argument("--floors", nargs="*", default=None)
    parser.add_argument("--poses", type=Path, default=None, help="read the views from this file instead")
    parser.add_argument("--cache_dir", type=Path, default=None)
    parser.add_argument("--no_validate", action="store_true")
    args = parser.parse_args()
    main(args.dataset, args.output, load_conf(args.conf), args.floors, args.poses, args.cache_dir,
         not args.no_validate)
