"""Release models: trained once by `make train`, committed under `models/` as safetensors, each
with a card (`models/<name>.json`) that says what it is and how it was made:

    name, kind, architecture (the config it is loaded into), recipe (the training parameters),
    data (the training data's artefact keys), steps, train_cpu_s, wall_s, machine, commit,
    dtype, sha256 and bytes of the weights file, curve (validation: step -> error), metric,
    reproduce (the command that retrains it), plus what the model needs beside its weights.

`load_model` checks the file against the card's sha256 and the card's architecture against
the module it is loaded into, and fails with a clear error on either mismatch. A released
model is identified by its card (its sha256), not by the cache key of the code that trains it.

`LFM3D_MODELS` moves the `models/` folder (tests).
"""
from __future__ import annotations

import hashlib
import os
import platform
import subprocess
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from lfm3d.io import CorruptFileError, config_differences, read_json, write_json

from .cache import REPO_ROOT

CARD_KEYS = ("name", "kind", "architecture", "recipe", "data", "steps", "train_cpu_s", "wall_s", "machine",
             "commit", "dtype", "sha256", "bytes", "curve", "metric", "reproduce")


class ModelMismatchError(ValueError):
    """A released model's card does not describe the architecture it is being loaded into."""


def models_dir() -> Path:
    return Path(os.environ.get("LFM3D_MODELS", REPO_ROOT / "models"))


def weights_path(name: str) -> Path:
    return models_dir() / f"{name}.safetensors"


def card_path(name: str) -> Path:
    return models_dir() / f"{name}.json"


def released(name: str) -> bool:
    return card_path(name).exists()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def repo_commit() -> str:
    """HEAD of the repository, with "-dirty" when lfm3d/ has uncommitted changes ("unknown"
    outside a git checkout)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "lfm3d"], cwd=REPO_ROOT, capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def machine() -> str:
    """This machine in words: CPU count, torch threads, CUDA device if any."""
    gpu = f", {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return (f"{platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, "
            f"{torch.get_num_threads()} torch threads{gpu}")


def state_tensors(module: torch.nn.Module, half: bool) -> dict[str, torch.Tensor]:
    """The module's state as contiguous CPU tensors; floating ones in fp16 when `half`."""
    out = {}
    for k, v in module.state_dict().items():
        v = v.detach().cpu()
        out[k] = (v.half() if half and v.is_floating_point() else v).contiguous()
    return out


def save_model(name: str, module: torch.nn.Module, card: dict, half: bool) -> dict:
    """Write models/<name>.safetensors (fp16 when `half`) and its card (`card` + name, dtype,
    sha256, bytes), both atomically; returns the card. The card must hold every CARD_KEYS
    field but those this function fills."""
    missing = [k for k in CARD_KEYS if k not in card and k not in ("name", "dtype", "sha256", "bytes")]
    if missing:
        raise ValueError(f"card of {name!r} lacks {missing}")
    path = weights_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        save_file(state_tensors(module, half), str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    card = {**card, "name": name, "dtype": "float16" if half else "float32", "sha256": sha256_file(path),
            "bytes": path.stat().st_size}
    write_json(card_path(name), card)
    return card


def read_card(name: str, required: tuple[str, ...] = ()) -> dict:
    """The card of a released model, checked: every CARD_KEYS field and the `required` ones
    present, the weights file there with the card's sha256 (else CorruptFileError naming both)."""
    path = card_path(name)
    if not path.exists():
        raise FileNotFoundError(f"no released model {name!r}: {path} is missing (`make train` trains it)")
    card = read_json(path, required=CARD_KEYS + tuple(required))
    weights = weights_path(name)
    if not weights.exists():
        raise CorruptFileError(f"{path} describes {weights}, which is missing")
    digest = sha256_file(weights)
    if digest != card["sha256"]:
        raise CorruptFileError(f"{weights} has sha256 {digest[:12]}..., its card {path} says "
                               f"{card['sha256'][:12]}...: damaged, replaced, or written by an interrupted "
                               f"`make train`; restore both from git or retrain (`make train`)")
    return card


def load_model(name: str, module: torch.nn.Module, architecture: dict) -> dict:
    """Load the released weights of `name` into `module` (built from `architecture`, a dict of
    its config) after `read_card`'s checks; the card's architecture must equal `architecture`
    (else ModelMismatchError naming every field that differs). Returns the card."""
    card = read_card(name)
    diffs = config_differences(card["architecture"], architecture, ("card", "code"))
    if diffs:
        raise ModelMismatchError(f"released model {name!r} ({card_path(name)}) was trained as another architecture: "
                                 f"{'; '.join(diffs)}; retrain it (`make train`) or check out "
                                 f"its commit {card['commit']}")
    try:
        state = load_file(str(weights_path(name)))
    except Exception as e:  # safetensors raises its own error types for damaged headers
        raise CorruptFileError(f"cannot read {weights_path(name)}: {e}") from e
    like = module.state_dict()
    try:
        module.load_state_dict({k: v.to(like[k].dtype) if k in like else v for k, v in state.items()})
    except RuntimeError as e:
        raise ModelMismatchError(f"released model {name!r} does not fit its architecture: {e}") from e
    return card
