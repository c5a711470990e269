"""The experiments' trained matchers as evaluation `Method`s (lfm3d.evaluation): a variant's
model with the 3D signal source it was trained with (or another one), memoized per pair. Kept
apart from `matchers` so that the matchers' cache keys do not follow this glue's code.
"""
from __future__ import annotations

from typing import Callable

from lfm3d import train
from lfm3d.evaluation import Method, memoized_matcher

from .estimators import make_source
from .matchers import Variant, load_variant, stage1_or_pretrained, variant_by_name
from .rows import PRETRAINED_2D
from .scales import Scale, get_scale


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
    pretrained LightGlue backbone) or an `all_variants()` name (`matchers.load_variant`: the
    release model of training seed `seed`, or trained on first use), with its 3D signal
    `source` (default: the one it was trained with)."""
    S = get_scale(scale)
    if name == PRETRAINED_2D:
        model, src = stage1_or_pretrained(S, progress), None
    else:
        variant = variant_by_name(name)
        model = load_variant(S, name, seed, progress)
        src = variant_source(S, variant, source)
    return Method(label or name, S.features.extractor, memoized_matcher(train.pair_matcher(model, src)),
                  nocs_filter, nocs_maps)
