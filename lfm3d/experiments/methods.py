"""The experiments' trained matchers as evaluation `Method`s (lfm3d.evaluation): a variant's
model (a release matcher of models/, or trained on first use) with the 3D signal source it was
trained with (or another one), memoized per pair, its forward passes stored on disk by
content (`StoredForward`). Kept apart from `matchers` so that the matchers' cache keys do not
follow this glue's code.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, replace
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from lfm3d import io, train
from lfm3d.evaluation import Method, memoized_matcher
from lfm3d.io import wheel_file
from lfm3d.matcher import LIGHTGLUE_WEIGHTS, Matcher, MatcherConfig, pretrained_lightglue_base

from . import models
from .cache import run_dir, slug
from .estimators import make_source
from .matchers import (Variant, ensure_variant, release_artefact, stage1_or_pretrained, train_release_variant,
                       variant_artefact, variant_by_name, variant_config)
from .rows import PRETRAINED_2D
from .scales import MatcherReleaseScale, Scale, get_scale


def release_name(variant: Variant, seed: int) -> str:
    """models/<name>.safetensors of a release matcher: 'matcher-lfm-3d-nocs-shoe-seed0'."""
    return f"matcher-{slug(variant.name)}-seed{seed}"


def lightglue_base(config: MatcherConfig) -> models.Base | None:
    """The pretrained ALIKED LightGlue weights a release matcher of `config` was finetuned
    from (what its int8-delta file stores the difference from; read once per layer count);
    None for another backbone."""
    return _lightglue_base(config.layers) if config.backbone == "lightglue" else None


@lru_cache(maxsize=4)
def _lightglue_base(layers: int) -> models.Base:
    distribution, relative = LIGHTGLUE_WEIGHTS
    return models.Base(pretrained_lightglue_base(layers),
                       f"{distribution}=={metadata.version(distribution)} {relative}",
                       models.sha256_file(wheel_file(distribution, relative)))


# what of a release recipe a released model must have been trained by (`load_variant`), with the
# value a card that lacks the field (written before it) was trained at
RECIPE_DEFAULTS = {k: json.loads(json.dumps(getattr(MatcherReleaseScale(), k)))
                   for k in ("steps", "instances", "pairs", "image_size", "bf16", "patience")}


def is_released(scale: str | Scale, name: str) -> bool:
    """Whether `name` (a variant) is one of the scale's release matchers."""
    return name in get_scale(scale).matcher_release.names


def release_seed(scale: str | Scale, name: str, seed: int | None) -> int:
    """The training seed of release matcher `name` (`seed`, default the first), checked."""
    seeds = get_scale(scale).matcher_release.seeds_of(name)
    seed = seeds[0] if seed is None else seed
    if seed not in seeds:
        raise ValueError(f"{name!r} is released for training seeds {seeds}, not {seed}")
    return seed


def load_variant(scale: str | Scale, name: str, seed: int | None = None, progress: bool = True) -> Matcher:
    """The trained matcher of variant `name`. A release matcher of the scale (training seed
    `seed`, default the first): the committed model of models/ (checked against its card:
    architecture, sha256, and its steps against the scale's, else models.ModelMismatchError) when
    `matcher_release.from_models`, else trained on first use (`matchers.train_release_variant`
    at its own steps, cached in runs/). Any other variant: trained on first use
    (`ensure_variant`, the scale's seed only)."""
    S = get_scale(scale)
    variant = variant_by_name(name)
    if is_released(S, name):
        seed = release_seed(S, name, seed)
        if not S.matcher_release.from_models:
            path = train_release_variant(S.for_release_matcher(name), variant, seed, progress)
            return train.load_trained(path).eval()
        config = variant_config(S, variant)
        model = Matcher(config, pretrained=False)
        card = models.load_model(release_name(variant, seed), model, asdict(config), lightglue_base(config))
        recipe, carded = asdict(S.for_release_matcher(name).matcher_release), card["recipe"]["release"]
        differ = io.config_differences({k: carded.get(k, v0) for k, v0 in RECIPE_DEFAULTS.items()},  # absent: default
                                       {k: recipe[k] for k in RECIPE_DEFAULTS}, ("card", "scale"))
        if differ:
            raise models.ModelMismatchError(f"released model {card['name']!r} was trained by another recipe than "
                                            f"scale {S.name!r} gives {name!r}: {'; '.join(differ)}: retrain it "
                                            "(`make train`)")
        return model.eval()
    if seed not in (None, S.seed):
        raise ValueError(f"{name!r} is not a release matcher of scale {S.name!r}: only seed {S.seed} is trained")
    return train.load_trained(ensure_variant(S, variant, progress))


def trained_without_models(scale: str | Scale, name: str, seed: int | None = None) -> bool:
    """Whether `load_variant` would train `name` now (no cached model, none to load)."""
    S = get_scale(scale)
    if is_released(S, name):
        if S.matcher_release.from_models:
            return False
        artefact = release_artefact(S.for_release_matcher(name), variant_by_name(name), release_seed(S, name, seed))
        return not (artefact.folder / "model.pt").exists()
    return not (variant_artefact(S, variant_by_name(name)).folder / "model.pt").exists()


def variant_source(scale: str | Scale, variant: Variant, source=None):
    """The 3D signal source a variant is evaluated with: `source` if given, else the one it was
    trained with (`estimators.make_source(variant.source_spec)`); None for 2D variants."""
    if variant.signal is None:
        return None
    return source if source is not None else make_source(variant.source_spec, scale, variant.category or "shoe")


def learned_method(scale: str | Scale, name: str, source=None, label: str | None = None,
                   nocs_filter: float | None = None, nocs_maps: Callable | None = None,
                   progress: bool = False, seed: int | None = None) -> Method:
    """A Method of a trained matcher on the scale's features: `PRETRAINED_2D` (stage 1, or the
    pretrained LightGlue backbone) or an `all_variants()` name (`load_variant`: the
    release model of training seed `seed`, or trained on first use), with its 3D signal
    `source` (default: the one it was trained with)."""
    S = get_scale(scale)
    if name == PRETRAINED_2D:
        model, src = stage1_or_pretrained(S, progress), None
    else:
        variant = variant_by_name(name)
        model = load_variant(S, name, seed, progress)
        src = variant_source(S, variant, source)
    stored = StoredForward(at_match_threshold(S, model), run_dir(S.name, "predictions"))
    return Method(label or name, S.features.extractor, memoized_matcher(train.pair_matcher(stored, src)),
                  nocs_filter, nocs_maps)


def at_match_threshold(scale: str | Scale, model: Matcher) -> Matcher:
    """`model` taking its matches at the scale's evaluation `match_threshold` (the probability a
    mutual match of the assignment must exceed), in place; unchanged where the scale has none."""
    S = get_scale(scale)
    if S.match_threshold is not None:
        model.config = replace(model.config, match_threshold=S.match_threshold)
    return model


class StoredForward(torch.nn.Module):
    """`model`'s forward on one collated pair, stored on disk by content: the file under
    `folder/<model key>/` is named by a hash of every input tensor (keypoints, descriptors,
    scores, image sizes, 3D signals at the keypoints), of the device they are on and of the
    autocast the forward runs in (`train.pair_matcher(bf16=True)`), the model
    key by a hash of its config, its weights and buffers, the code of `lfm3d.matcher` and of this
    module and the torch and kornia versions (its layers). A changed model, feature or signal
    thus finds no file, never a stale one; the tables that evaluate one matcher on the same pairs
    (Table 1, Fig. 4, Tables 2 and 4, the signal-noise curve) run it once. Weights changed in
    place after wrapping are noticed (torch's version counters) and re-keyed; a model in
    training mode is run, nothing stored. Returns what `train.pair_matcher` reads: matches0
    (1, N0) int64 and matching_scores0 (1, N0) float32. A file that cannot be read or does not
    fit the pair is recomputed and rewritten."""

    def __init__(self, model: Matcher, folder: Path):
        super().__init__()
        self.model, self.root = model, Path(folder)
        self._versions, self.folder = None, None
        self._rekey()

    @property
    def config(self):
        return self.model.config

    def _rekey(self) -> None:
        state = sorted(self.model.state_dict().items())
        config = json.dumps(asdict(self.model.config), sort_keys=True, default=str)
        versions = (config, *(tensor._version for _, tensor in state))
        if versions == self._versions:
            return
        h = hashlib.sha256(config.encode())
        h.update(f"{io.source_fingerprint('matcher', 'experiments.methods')} torch {torch.__version__} "
                 f"kornia {metadata.version('kornia')}".encode())
        for name, tensor in state:
            h.update(_tensor_fingerprint(name, tensor))
        self._versions, self.folder = versions, self.root / h.hexdigest()[:16]

    @torch.no_grad()
    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        if self.model.training:                  # batch statistics: not a stored result
            return self.model(batch)
        self._rekey()
        device = batch["keypoints0"].device.type
        h = hashlib.sha256(device.encode())
        if torch.is_autocast_enabled(device):    # a bf16 forward is not the float32 one
            h.update(f"autocast {torch.get_autocast_dtype(device)}".encode())
        for name, value in sorted(batch.items()):
            h.update(_tensor_fingerprint(name, value))
        path = self.folder / f"{h.hexdigest()[:24]}.npz"
        n0, n1 = batch["keypoints0"].shape[1], batch["keypoints1"].shape[1]
        try:
            got = io.load_npz(path)
            m, s = got["matches0"], got["matching_scores0"]
            if (m.shape == s.shape == (1, n0) and m.dtype == np.int64 and s.dtype == np.float32
                    and ((m >= -1) & (m < n1)).all()):
                return {"matches0": torch.from_numpy(m), "matching_scores0": torch.from_numpy(s)}
        except (FileNotFoundError, io.CorruptFileError, KeyError):
            pass
        out = self.model(batch)
        arrays = {k: out[k].cpu().numpy() for k in ("matches0", "matching_scores0")}
        io.save_npz(path, arrays, compress=False)
        return {k: torch.from_numpy(v) for k, v in arrays.items()}


def _tensor_fingerprint(name: str, value) -> bytes:
    """Name, dtype, shape and bytes of a tensor or array, for a content hash."""
    array = np.ascontiguousarray(value.detach().cpu().numpy() if torch.is_tensor(value) else np.asarray(value))
    return f"{name} {array.dtype.str} {array.shape}".encode() + array.tobytes()
