"""The matchers `lfm3d match` and notebook `10_your_photos` offer by name, built from the
experiments' models (`methods.load_variant`): at scale `release` the committed release models
(the signal networks and every matcher), at another scale the scale's own, trained on first use.
"""
from __future__ import annotations

import sys

from lfm3d import baselines, train
from lfm3d.signals import memoized_source

from .matchers import variant_by_name
from .methods import at_match_threshold, load_variant, trained_without_models, variant_source
from .rows import ALIKED_LIGHTGLUE
from .scales import get_scale

# name -> (row of the experiments, what it is)
MODELS = {"pretrained": (ALIKED_LIGHTGLUE.name, "ALIKED + the pretrained LightGlue, all 9 layers (no finetuning)"),
          "finetuned": ("SG-Finetuned (generic)", "the 2D matcher finetuned on every seen category"),
          "lfm3d-depth": ("LFM-3D MDE (generic)", "LFM-3D with the inverse-depth network (every seen category)"),
          "lfm3d-nocs": ("LFM-3D NOCS (shoe)", "LFM-3D with the shoe NOCS network (shoes only)")}
# the default: on the real temple pairs at 60-120 deg (43 pairs, figures/table1_temple_learned.md)
# it led at 3 layers (11.6 % Acc@15 against 4.7, b0402d9); at 9 layers it is 1 pair behind the
# finetuned and pretrained ones (2.3 against 4.7 %, d1751f1); kept for its validation precision
# (cards); not resolved (docs/studies.md)
DEFAULT_MODEL = "lfm3d-depth"


def photo_matcher(name: str, scale="release", progress: bool = True):
    """(match callable for `matching.match_images`, its 3D signal source or None) of the model
    `name` (a key of MODELS) at `scale`: a release model, or trained on first use (a line on
    stderr says so)."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {', '.join(MODELS)}")
    S = get_scale(scale)
    row = MODELS[name][0]
    if row == ALIKED_LIGHTGLUE.name:
        return pretrained_lightglue, None
    variant = variant_by_name(row)
    if trained_without_models(S, row):
        print(f"lfm3d: training the `{S.name}` model {row!r} on first use (cached under runs/{S.name}/; "
              "minutes to an hour on a CPU)", file=sys.stderr)
    model = at_match_threshold(S, load_variant(S, row, progress=progress))   # as the tables measured it
    source = variant_source(S, variant)            # None for a 2D matcher
    source = None if source is None else memoized_source(source)
    return train.pair_matcher(model, source), source


def pretrained_lightglue(pair: dict, feats0: dict, feats1: dict):
    """The wheel's ALIKED LightGlue as a `match_images` matcher."""
    return baselines.lightglue_match(feats0, feats1, pair["rgb0"].shape[1::-1], pair["rgb1"].shape[1::-1])
