"""On-disk datasets as folders of shards `shard-00000.npz` (written with `lfm3d.io.save_npz`:
atomic and byte-deterministic) plus `manifest.json` holding every parameter and the items'
schema (key -> dtype kind and shape). Shard k's content depends only on the parameters and k
(its random generator is seeded with (seed, k)), so shards can be written in any order, by
independent processes (`shard=(k, n)`), and a rerun after a crash skips the complete shards and
redoes the others (a truncated shard cannot appear: writes are atomic; one damaged later is
redone when its zip directory is unreadable or its items do not fit the schema, and otherwise
raises `CorruptFileError` naming it when read). `ShardDataset` reads items back as dicts.
"""
from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np
import tqdm

from lfm3d import io

MANIFEST = "manifest.json"


MANIFEST_KEYS = ("kind", "params", "n_items", "items_per_shard", "n_shards", "shards")


STALE_TMP_SECONDS = 3600.0   # a shard's temporary file older than this is a dead writer's


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def _pack(items: list[dict]) -> dict[str, np.ndarray]:
    """Items (dicts of arrays / str / numbers) as one flat dict `0003_rgb0 -> array`."""
    out = {"count": np.array(len(items), dtype=np.int64)}
    for i, item in enumerate(items):
        for key, value in item.items():
            out[f"{i:04d}_{key}"] = np.asarray(value)
    return out


def _unpack(arrays: dict[str, np.ndarray], i: int) -> dict:
    prefix = f"{i:04d}_"
    item = {}
    for name, value in arrays.items():
        if name.startswith(prefix):
            key = name[len(prefix):]
            item[key] = value.item() if value.ndim == 0 else value
    return item


def item_schema(items: list[dict]) -> dict[str, dict]:
    """The schema inferred from made items (the first one): key -> {"kind": numpy dtype kind,
    "shape": [None] * ndim} (every size free: which are fixed is for the writer to declare)."""
    return {key: {"kind": np.asarray(value).dtype.kind, "shape": [None] * np.asarray(value).ndim}
            for key, value in items[0].items()} if items else {}


def _schema_json(schema: dict) -> dict[str, dict]:
    """A declared schema, key -> (kind, shape with None for a free size) or {"kind", "shape"},
    in the manifest's form {"kind": "u", "shape": [None, None, 3]}."""
    out = {}
    for key, spec in schema.items():
        kind, shape = (spec["kind"], spec["shape"]) if isinstance(spec, dict) else spec
        out[key] = {"kind": str(kind), "shape": [None if n is None else int(n) for n in shape]}
    return out


def _npz_headers(path: Path) -> dict[str, tuple[np.dtype, tuple]]:
    """name -> (dtype, shape) of every array of an .npz from the .npy headers alone (the data,
    images included, is not decompressed)."""
    out = {}
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read(f)
            out[info.filename.removesuffix(".npy")] = (dtype, tuple(shape))
    return out


def _schema_problem(headers: dict[str, tuple[np.dtype, tuple]], count: int, schema: dict | None) -> str | None:
    """What makes a shard's arrays (name -> (dtype, shape)) differ from `count` items of
    `schema` (the first difference, naming the item and key), or None."""
    if schema is None:
        return None
    for i in range(count):
        prefix = f"{i:04d}_"
        keys = {name[len(prefix):] for name in headers if name.startswith(prefix)}
        missing, unexpected = sorted(set(schema) - keys), sorted(keys - set(schema))
        if missing:
            return f"item {i} lacks key {missing[0]!r} (unexpected keys: {unexpected})"
        if unexpected:
            return f"item {i} has the unexpected key {unexpected[0]!r}"
        for key, spec in schema.items():
            dtype, shape = headers[prefix + key]
            want = spec["shape"]
            if dtype.kind != spec["kind"] or len(shape) != len(want) or any(
                    n is not None and n != m for n, m in zip(want, shape)):
                return (f"item {i} key {key!r} is {dtype} {shape}, the schema says kind {spec['kind']!r} "
                        f"shape {tuple(want)} (None: any size)")
    return None


def _shard_ok(path: Path, count: int, schema: dict | None = None) -> bool:
    """True if `path` is a complete shard holding `count` items of `schema` (keys, dtype kinds,
    shapes). Cheap: reads the zip directory (at the end of the file, so a truncated file
    fails), the item count and the arrays' headers, not the images."""
    if not path.exists():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["count"]) != count:
                return False
        return _schema_problem(_npz_headers(path), count, schema) is None
    except Exception:  # not a zip, truncated, or no count: redo it
        return False


def write_shards(root: str | Path, kind: str, params: dict, n_items: int, items_per_shard: int,
                 make_items: Callable[[np.random.Generator, range], list[dict]],
                 shard: tuple[int, int] | None = None, progress: bool = True, schema: dict | None = None) -> Path:
    """Write the shards of a dataset (shared by pairs and homography pairs).

    make_items(rng, item_indices) -> list of item dicts; called once per shard with that
    shard's generator, seeded with (params["seed"], shard index). shard=(k, n) writes only the
    shards k, k+n, k+2n, ... Complete shards are skipped. Several writers may write the same
    folder at once (independent processes, even of the same shards): each writes its own
    temporary file and renames it into place, with the same bytes. A temporary file is
    therefore only removed once stale, older than `STALE_TMP_SECONDS` (1 h; a shard is
    written in seconds), when its shard is started: a dead writer's leftover stays until then
    (a hidden `.shard-*.tmp` file that readers ignore).

    `schema` (key -> (dtype kind, shape), None for a size that varies, e.g. {"rgb0": ("u",
    (None, None, 3)), "K0": ("f", (3, 3))}) is recorded in the manifest; without one, the kinds
    and ranks of the first items made are (`item_schema`). A shard whose items do not fit it
    (a renamed key, a string angle) is not complete: it is written again; items made that do
    not fit are a ValueError naming the shard and the key. Returns `root`."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    n_shards = -(-n_items // items_per_shard)
    manifest = {"kind": kind, "params": params, "n_items": n_items, "items_per_shard": items_per_shard,
                "n_shards": n_shards, "shards": [shard_name(k) for k in range(n_shards)],
                "schema": None if schema is None else _schema_json(schema)}
    manifest = json.loads(json.dumps(manifest, sort_keys=True, default=str))  # tuples -> lists
    mpath = root / MANIFEST
    if mpath.exists():
        existing = io.read_json(mpath, MANIFEST_KEYS)
        if schema is None:   # inferred: the recorded one
            manifest["schema"] = existing.get("schema")
        if existing != manifest:
            raise ValueError(f"{root} holds a different dataset (its {MANIFEST} has other parameters)")
    elif schema is not None:
        io.write_json(mpath, manifest)
    k0, step = shard or (0, 1)
    if not (0 <= k0 < step):
        raise ValueError(f"shard must be (k, n) with 0 <= k < n, got {shard}")
    mine = range(k0, n_shards, step)
    for k in tqdm.tqdm(mine, desc=f"{kind} {root.name}", disable=not progress, unit="shard"):
        path = root / shard_name(k)
        for tmp in root.glob(f".{path.name}.*.tmp"):   # another writer's may be in progress
            try:
                if time.time() - tmp.stat().st_mtime > STALE_TMP_SECONDS:
                    tmp.unlink(missing_ok=True)
            except FileNotFoundError:   # renamed or removed by its writer meanwhile
                pass
        indices = range(k * items_per_shard, min(n_items, (k + 1) * items_per_shard))
        if manifest["schema"] is not None and _shard_ok(path, len(indices), manifest["schema"]):
            continue
        rng = np.random.default_rng([int(params["seed"]), k])
        items = make_items(rng, indices)
        if manifest["schema"] is None:   # inferred from the first items made, then recorded
            manifest["schema"] = item_schema(items)
            io.write_json(mpath, manifest)
        arrays = _pack(items)
        problem = _schema_problem({n: (a.dtype, a.shape) for n, a in arrays.items()}, len(indices),
                                  manifest["schema"])
        if problem:
            raise ValueError(f"make_items made {path.name} of {root} unlike its schema: {problem}")
        io.save_npz(path, arrays)
    return root


class ShardDataset:
    """Items of a shard folder written by `write_shards`, read back as dicts (a torch Dataset:
    `len`, indexing; keeps the last shard read in memory). A corrupt shard raises
    `io.CorruptFileError` naming it; a missing one FileNotFoundError."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        mpath = self.root / MANIFEST
        if not mpath.exists():
            raise FileNotFoundError(f"no {MANIFEST} in {self.root}: write the dataset first")
        self.manifest = io.read_json(mpath, MANIFEST_KEYS)
        self.params = self.manifest["params"]
        self._cached: tuple[int, dict] | None = None

    def __len__(self) -> int:
        return int(self.manifest["n_items"])

    def missing_shards(self) -> list[str]:
        return [name for name in self.manifest["shards"] if not (self.root / name).exists()]

    def _shard(self, k: int) -> dict:
        if self._cached is None or self._cached[0] != k:
            path = self.root / self.manifest["shards"][k]
            if not path.exists():
                raise FileNotFoundError(f"missing shard {path}: rerun the writer to complete the dataset")
            arrays = io.load_npz(path)
            try:
                count = int(arrays["count"])
            except (KeyError, TypeError, ValueError) as e:
                raise io.CorruptFileError(f"corrupt shard {path}: no item count ({e})") from e
            problem = _schema_problem({n: (a.dtype, a.shape) for n, a in arrays.items()}, count,
                                      self.manifest.get("schema"))
            if problem:
                raise io.CorruptFileError(f"corrupt shard {path}: {problem}; rerun the writer to redo it")
            self._cached = (k, arrays)
        return self._cached[1]

    def column(self, key: str) -> np.ndarray:
        """One scalar field of every item (e.g. "angle"), read without decompressing images."""
        values = []
        for name in self.manifest["shards"]:
            path = self.root / name
            if not path.exists():
                raise FileNotFoundError(f"missing shard {path}: rerun the writer to complete the dataset")
            try:
                with np.load(path, allow_pickle=False) as z:
                    count = int(z["count"])
                    problem = _schema_problem(_npz_headers(path), count, self.manifest.get("schema"))
                    if not problem:
                        values += [z[f"{i:04d}_{key}"].item() for i in range(count)]
            except Exception as e:  # zip, header or missing-key errors of a damaged shard
                raise io.CorruptFileError(f"corrupt or truncated file {path}: {e}") from e
            if problem:
                raise io.CorruptFileError(f"corrupt shard {path}: {problem}; rerun the writer to redo it")
        return np.array(values)

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items in {self.root}")
        index %= len(self)
        per = int(self.manifest["items_per_shard"])
        return _unpack(self._shard(index // per), index % per)
