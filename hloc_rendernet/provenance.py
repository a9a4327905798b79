"""Provenance records: what made each output file, checked before a file is reused, replaced or appended to.

A record is a JSON-able dict::

    {"step": "extract_features", "version": "0.1.0", "conf": {...}, "conf_hash": sha256, "inputs": {name: identity}}

- ``conf`` is the conf as the step used it (``conf_hash``: sha256 of its canonical JSON: sorted keys, no spaces);
- an identity is a dataset's (:func:`dataset_identity`: resolved root, sha256 of the sorted name list, count; or
  :func:`root_identity` for files that hold one group per name and grow by name), an upstream file's
  (:func:`file_identity`: ``record:<sha256 of its record>`` when it has a record, else ``sha256:<content>``), or a
  checkpoint's (content sha256);
- ``derived`` (optional): records of steps that later added to the file in place (:mod:`build_virtual_db` adds
  its virtual views to a copy of the real features.h5 / global-feats.h5: the file then is another input
  downstream, so its identity changes; :func:`ancestors` lists the identities it had before).

Where a record lives: in the HDF5 files we write, the root attribute :data:`H5_ATTR` (JSON string); beside any
other file (pairs, results, logs, npz models, JSON reports, eval.json, ablation.md, figures, caches) and beside
files hloc's own steps write, a sidecar ``<file>.provenance.json`` holding the record and the sha256 of the
file's content when written (pairs files cannot take a comment: hloc's parse_retrieval reads every line; results
go to visuallocalization.net as they are). A text file whose content no longer matches its sidecar was edited
by someone: it is not ours any more.

:func:`prepare` is the one rule every step applies before writing a file:

- absent: ``"new"``;
- our record, equal (step, conf_hash, inputs, derived): ``"reuse"`` (the step skips as it always did; skipping
  items inside a file, e.g. names already in features.h5, happens only then);
- our record of the same step, different: with ``overwrite`` the file (and its sidecar) is deleted and ``"new"``
  returned, else :class:`ProvenanceError`, one line naming the file, the first difference and what to do;
- ``overwrite`` recomputes a file of ours whatever its record, as hloc's steps do under ``overwrite`` (an HDF5 file
  is identified by its record, not its content, so this is the way to redo one that was damaged): it is deleted
  and ``"new"`` returned, once per process. A file this process made under the same record is reused: a pipeline
  reaches a file through several steps (the features through the baseline and each VA row) and must not redo it
  each time. ``recompute=False`` keeps a file of ours with an equal record even under overwrite (eval.json, which
  gathers rows of several runs: its rows are what is recomputed);
- no record, a record of another step, or content edited since: :class:`ProvenanceError` always, even with
  ``overwrite``: a file we cannot prove we wrote is never deleted, overwritten or appended to.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Iterable

import numpy as np

from . import __version__

H5_ATTR = "hloc_rendernet_provenance"
SIDECAR_SUFFIX = ".provenance.json"
H5_SUFFIXES = (".h5", ".hdf5")
HOW = "pass --overwrite (overwrite=True) to replace it, or use another --outputs folder"


class ProvenanceError(ValueError):
    """An output file exists and cannot be reused or replaced (one line: the file, why, how to proceed)."""


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    return repr(obj)


def canonical(obj) -> str:
    """Canonical JSON (sorted keys, no spaces) of a JSON-able object."""
    return json.dumps(_jsonable(obj), sort_keys=True, separators=(",", ":"))


def sha256_of(obj) -> str:
    return hashlib.sha256(canonical(obj).encode()).hexdigest()


def content_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """sha256 of a file's bytes, read in 4 MB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def names_sha256(names: Iterable[str]) -> str:
    return hashlib.sha256("\n".join(sorted(names)).encode()).hexdigest()


def dataset_identity(root: Path, names: Iterable[str]) -> dict:
    """A dataset as a step used it: its resolved root and the sorted list of the names it read."""
    names = list(names)
    return {"root": str(Path(root).resolve()), "images": names_sha256(names), "count": len(names)}


def root_identity(root: Path) -> dict:
    """A dataset's root alone: for files keyed by name that grow by name (features.h5, global-feats.h5, matches.h5):
    a group depends on the image of that name under this root, not on which other names the file holds."""
    return {"root": str(Path(root).resolve())}


def checkpoint_identity(path: Path | None) -> str | None:
    return None if path is None else "sha256:" + content_sha256(Path(path))


def make_record(step: str, conf, inputs: dict) -> dict:
    conf = _jsonable(conf)
    return {"step": step, "version": __version__, "conf": conf, "conf_hash": sha256_of(conf),
            "inputs": _jsonable(inputs)}


def record_hash(record: dict) -> str:
    return sha256_of(record)


def sidecar(path: Path) -> Path:
    return Path(str(path) + SIDECAR_SUFFIX)


def is_h5(path: Path) -> bool:
    return Path(path).suffix.lower() in H5_SUFFIXES


def _read_h5_attr(path: Path) -> dict | None:
    from .io import open_h5
    with open_h5(path, "r") as fd:  # an unreadable file: io.FormatError naming it (never touched either way)
        raw = fd.attrs.get(H5_ATTR)
    if raw is None:
        return None
    return json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))


def read_state(path: Path) -> tuple[dict | None, str]:
    """(record, state) of an existing file: state "ok" (our record), "none" (no record) or "modified" (a sidecar
    whose content hash the file no longer has)."""
    path = Path(path)
    if is_h5(path):
        record = _read_h5_attr(path)
        if record is not None:
            return record, "ok"
    car = sidecar(path)
    if not car.is_file():
        return None, "none"
    try:
        data = json.loads(car.read_text())
        record, digest = data["record"], data.get("sha256")
    except (ValueError, KeyError, TypeError):
        return None, "none"
    if digest is not None and not is_h5(path) and content_sha256(path) != digest:
        return record, "modified"
    return record, "ok"


def read_record(path: Path) -> dict | None:
    """Our record of an existing file, or None (no record, or a text file edited since it was written)."""
    record, state = read_state(path)
    return record if state == "ok" else None


def file_identity(path: Path | None) -> str | None:
    """An upstream file: ``record:<sha256>`` of its record, else ``sha256:<content>``."""
    if path is None:
        return None
    record = read_record(path)
    return "record:" + record_hash(record) if record is not None else "sha256:" + content_sha256(Path(path))


def ancestors(record: dict) -> list[str]:
    """The identities the file had: its record with the first k ``derived`` entries, k = 0..len (last: now)."""
    derived = record.get("derived") or []
    base = {k: v for k, v in record.items() if k != "derived"}
    return ["record:" + record_hash({**base, "derived": derived[:k]} if k else base) for k in range(len(derived) + 1)]


def with_derived(record: dict, entry: dict) -> dict:
    """record with ``entry`` (another step's record) appended to its ``derived`` list (if not there already)."""
    derived = list(record.get("derived") or [])
    if not derived or derived[-1] != entry:
        derived.append(entry)
    return {**record, "derived": derived}


def base_record(record: dict) -> dict:
    return {k: v for k, v in record.items() if k != "derived"}


def _short(value) -> str:
    text = value if isinstance(value, str) else canonical(value)
    return text if len(text) <= 60 else text[:57] + "..."


def first_difference(old, new, prefix: str = "") -> str | None:
    """The first key (dotted path) whose value differs, with both values, or None."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            d = first_difference(old.get(k), new.get(k), f"{prefix}.{k}" if prefix else str(k))
            if d is not None:
                return d
        return None
    if canonical(old) != canonical(new):
        return f"{prefix} was {_short(old)}, now {_short(new)}"
    return None


def _compared(record: dict) -> dict:
    return {"step": record.get("step"), "conf": record.get("conf"), "inputs": record.get("inputs"),
            "derived": record.get("derived") or []}


def same(old: dict, new: dict) -> bool:
    return old.get("conf_hash") == new.get("conf_hash") and canonical(_compared(old)) == canonical(_compared(new))


def check_owned(path: Path, step: str | tuple, what: str = "file") -> dict:
    """The record of an existing file written by ``step`` (one step or several), else ProvenanceError."""
    steps = (step,) if isinstance(step, str) else tuple(step)
    record, state = read_state(path)
    if state == "modified":
        raise ProvenanceError(f"{what} {path} was changed after hloc_rendernet's {record.get('step')} wrote it (its "
                              f"content is not the one its provenance record {sidecar(path).name} names): it is not "
                              "overwritten; move it away or use another --outputs folder")
    if record is None:
        raise ProvenanceError(f"{what} {path} exists but has no hloc_rendernet provenance record (not written by "
                              f"this package's {steps[0]}): it is never overwritten; move it away or use another "
                              "--outputs folder")
    if record.get("step") not in steps:
        raise ProvenanceError(f"{what} {path} was written by hloc_rendernet's {record.get('step')}, not by "
                              f"{steps[0]}: it is not overwritten; move it away or use another --outputs folder")
    return record


def remove(path: Path):
    """Delete one of our files and its sidecar (after :func:`check_owned`)."""
    for p in (Path(path), sidecar(path)):
        if p.exists():
            p.unlink()


# Files this process made (or is making) under a record: {resolved path: record hash}; see prepare's overwrite.
_made: dict[str, str] = {}


def _key(path: Path) -> str:
    return str(Path(path).resolve())


def made_here(path: Path, record: dict) -> bool:
    """Whether this process made ``path`` under ``record`` (after a :func:`prepare` that returned "new")."""
    return _made.get(_key(path)) == record_hash(record)


def _keep(path: Path, old: dict, record: dict, overwrite: bool, recompute: bool) -> bool:
    return same(old, record) and (not overwrite or not recompute or made_here(path, record))


def _refusal(path: Path, old: dict, record: dict, what: str) -> ProvenanceError:
    diff = first_difference(_compared(old), _compared(record)) or "the conf hash differs"
    return ProvenanceError(f"{what} {path} was made by {record['step']} with other inputs ({diff}): {HOW}")


def prepare(path: Path, record: dict, overwrite: bool = False, what: str = "file", recompute: bool = True) -> str:
    """"new" or "reuse" for writing ``path`` with ``record``; under overwrite our file is deleted and recomputed
    (once per process; not if ``recompute`` is False and its record is equal); raises ProvenanceError otherwise
    (see the module docstring)."""
    path = Path(path)
    if path.exists():
        old = check_owned(path, record["step"], what)
        if _keep(path, old, record, overwrite, recompute):
            return "reuse"
        if not same(old, record) and not overwrite:
            raise _refusal(path, old, record, what)
        remove(path)
    elif sidecar(path).exists():  # a sidecar without its file: left by a deletion
        sidecar(path).unlink()
    _made[_key(path)] = record_hash(record)
    return "new"


def prepare_all(paths: list[Path], record: dict, overwrite: bool = False, what: str = "file") -> str:
    """:func:`prepare` of files written together (e.g. results and their logs): "reuse" only if all are; every
    file is checked before any is deleted."""
    paths = [Path(p) for p in paths]
    present = [p for p in paths if p.exists()]
    olds = [check_owned(p, record["step"], what) for p in present]
    if len(present) == len(paths) and all(_keep(p, o, record, overwrite, True) for p, o in zip(present, olds)):
        return "reuse"
    for p, old in zip(present, olds):
        if not same(old, record) and not overwrite:
            raise _refusal(p, old, record, what)
    for p in paths:
        if p.exists() or sidecar(p).exists():
            remove(p)
        _made[_key(p)] = record_hash(record)
    return "new"


def write_record(path: Path, record: dict, fd=None):
    """Record ``path``'s provenance after a successful write: the HDF5 root attribute (through ``fd``, an open
    h5py file, when given: set inside the atomic write), else a sidecar written atomically (tmp + os.replace)
    with the content's sha256 (HDF5 files: none, they are identified by their record)."""
    path = Path(path)
    if fd is not None:
        fd.attrs[H5_ATTR] = canonical(record)
        return
    data = {"record": _jsonable(record), "sha256": None if is_h5(path) else content_sha256(path)}
    car = sidecar(path)
    tmp = car.with_name(f"{car.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, car)


def write_text(path: Path, text: str, record: dict):
    """Write a text file atomically (tmp + os.replace), then its sidecar."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    write_record(path, record)


def copy_file(src: Path, dst: Path, overwrite: bool = False, kept=None, record: dict | None = None) -> Path:
    """Copy src (and its provenance) to dst atomically (a half-copied file never has dst's name); returns dst.

    An existing dst is kept if it is a copy of src: its record, without what build_virtual_db derived, is src's
    (``kept(dst_record, src_record)`` decides instead when given); a stale copy of ours is replaced under
    overwrite, else refused; a file without our record is never touched. ``record``: the record the copy gets
    where src has none of ours (a file another tool wrote, such as hloc's ``extract_features``)."""
    src, dst = Path(src), Path(dst)
    own_rec = read_record(src)
    src_rec = own_rec if own_rec is not None else record
    if dst.exists():
        old = check_owned(dst, src_rec["step"] if src_rec else "?", "copied file")
        ok = kept(old, src_rec) if kept is not None else \
            src_rec is not None and same(base_record(old), base_record(src_rec))
        if ok:
            return dst
        if not overwrite:
            diff = first_difference(base_record(old), src_rec or {})
            raise ProvenanceError(f"{dst} is not a copy of {src} any more ({diff}): {HOW}")
        remove(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".copy-partial")
    shutil.copyfile(src, tmp)
    if own_rec is None and record is not None and is_h5(dst):  # the HDF5 root attribute, inside the copy
        import h5py
        with h5py.File(tmp, "a") as fd:
            write_record(tmp, record, fd)
    if sidecar(src).exists():
        shutil.copyfile(sidecar(src), sidecar(dst))
    tmp.replace(dst)
    if own_rec is None and record is not None and not is_h5(dst):
        write_record(dst, record)
    return dst


def report_record(path: Path | None, step: str, what: str = "report") -> dict | None:
    """The record of a report a tool rewrites on every run (a bench's --json): call it before the work, so that a
    file without our record, or a report of another tool, is refused before anything runs; write with
    :func:`write_text`. None for no path."""
    if path is None:
        return None
    return guard(Path(path), step, {}, what=what)


def guard(path: Path, step: str, inputs: dict, conf=None, overwrite: bool = False, what: str = "file") -> dict:
    """The record of a report-like file that is rewritten on every run (ablation.md, fig4.png, JSON reports):
    a differing record of ours is refused unless overwrite, a file not ours always. Returns the record to write."""
    record = make_record(step, conf or {}, inputs)
    prepare(path, record, overwrite, what)
    return record
