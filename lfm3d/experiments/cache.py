"""The one cache rule of the experiments: every cached artefact (pair sets, features with their
labels, 3D signals at keypoints, signal networks, matcher checkpoints) is an `Artefact` whose key
is a hash of

    its own parameters + the keys of the artefacts it was made from + the source of the code
    (the `lfm3d` modules) that makes it,

and lives in `runs/<scale>/<kind>/<name>-<key>/` with `artefact.json` (those three parts spelled
out) beside what it holds. Change a parameter, an input or the code, and the key changes: the
artefact is rebuilt in a new folder, never reused stale. Evaluation records are not cached on
disk: the notebooks recompute them from cached features and models. A trained matcher's
forward passes are (`runs/<scale>/predictions/`, `methods.StoredForward`), keyed by content
instead: the model's weights and code and every input tensor, so they cannot be stale either.

`LFM3D_RUNS` moves the `runs/` root.
"""
from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import torch

from lfm3d import io

REPO_ROOT = Path(__file__).resolve().parents[2]


def runs_root() -> Path:
    return Path(os.environ.get("LFM3D_RUNS", REPO_ROOT / "runs"))


def run_dir(scale_name: str, *parts: str) -> Path:
    """`runs/<scale>/<parts...>`, created."""
    path = runs_root() / scale_name
    for part in parts:
        path = path / part
    path.mkdir(parents=True, exist_ok=True)
    return path


@dataclass(frozen=True, eq=False)
class Artefact:
    """A cached result: `kind` (folder under runs/<scale>/), a readable `name`, its JSON-able
    `params`, the artefacts it was made `from_`, and the `code` (module names under `lfm3d`,
    e.g. "render", "experiments.matchers") whose source makes it."""

    scale: str
    kind: str
    name: str
    params: dict
    from_: tuple["Artefact", ...] = ()
    code: tuple[str, ...] = ()
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def recipe(self) -> dict:
        """What the key hashes: params, the inputs' keys, the code fingerprint."""
        if "recipe" not in self._cache:
            params = json.loads(json.dumps(self.params, sort_keys=True, default=str))
            self._cache["recipe"] = {"params": params,
                                     "from": {f"{a.kind}/{a.name}": a.key for a in self.from_},
                                     "code": {m: io.source_fingerprint(m) for m in sorted(set(self.code))}}
        return self._cache["recipe"]

    @property
    def key(self) -> str:
        return io.params_key(self.recipe)

    @property
    def folder(self) -> Path:
        """runs/<scale>/<kind>/<name>-<key>/, created, with artefact.json written once."""
        path = artefact_folder(self.scale, self.kind, self.name, self.key)
        path.mkdir(parents=True, exist_ok=True)
        if not (path / "artefact.json").exists():
            io.write_json(path / "artefact.json", {"kind": self.kind, "name": self.name, **self.recipe})
        return path


def artefact_folder(scale_name: str, kind: str, name: str, key: str) -> Path:
    """Where the artefact `kind`/`name` of key `key` lives (not created): the folder of an
    artefact made earlier, found from the key its consumer recorded."""
    return runs_root() / scale_name / kind / f"{slug(name)}-{key}"


def slug(text: str) -> str:
    """A folder-safe lower-case name: 'LFM-3D NOCS (shoe)' -> 'lfm-3d-nocs-shoe'."""
    out = "".join(c if c.isalnum() else "-" for c in text.lower())
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-")


def cached_file(path: Path, build: Callable[[], object], save: Callable[[Path, object], object],
                load: Callable[[Path], object]):
    """`load(path)` when the file exists, else `build()`, saved there first (atomically by
    `save`), and returned."""
    if path.exists():
        return load(path)
    value = build()
    save(path, value)
    return value


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Torch's global generator seeded with `seed` inside the block (for building a network's
    initial weights) and restored after it: the caller's random state is left as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield
