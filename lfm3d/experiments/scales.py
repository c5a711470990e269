"""Scale presets of the experiments: `smoke` (tests), `small` (every model trained from scratch
inside `make figures` on a 2-core CPU), `release` (default: the committed release models, which
`make train` trains, evaluated at 512 px and 1024 keypoints), `paper` (the paper's sizes, for a GPU).

Each experiment step reads its own frozen section (`scale.data`, `scale.features`, ...); the
library modules never see a preset. Artefacts go under `runs/<scale>/` (lfm3d.experiments.cache).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class DataScale:
    image_size: int = 256            # longer image side in pixels (aspect ratio is randomized)
    train_image_size: int = 0        # the training pairs' (0: image_size)
    train_instances: int = 16        # instances per category used for training
    test_instances: int = 4          # held-out instances per category
    train_pairs: int = 256           # training pairs per category
    test_pairs: int = 64             # evaluation pairs per category (90-120 deg)
    unseen_test_pairs: int = 0       # evaluation pairs per unseen category (0: test_pairs)
    pairs_per_shard: int = 32
    train_angle: tuple[float, float] = (10.0, 120.0)  # optical-axis band for training pairs
    test_angle: tuple[float, float] = (90.0, 120.0)   # the paper's evaluation band
    homography_pairs: int = 512
    band_pairs: int = 120            # shoe test pairs, as many in each angle band (Acc@15 by band, beyond the paper)
    # Where the objects of every pair and crop set come from: "procedural" (lfm3d.shapes) or a
    # folder of Google Scanned Objects models with a category map (docs/meshes.md); instance i of
    # a category is its i-th model, so the instance ranges of the splits must exist there.
    mesh_source: str = "procedural"


@dataclass(frozen=True)
class FeatureScale:
    max_keypoints: int = 512
    extractor: str = "aliked"
    real_max_keypoints: int = 1024   # real photographs (temple, pairs files)
    real_image_scale: float = 1.0    # resize factor applied to real photographs
    real_pairs_per_band: int = 0     # at most this many temple pairs per angle band (0: all)
    eval_pairs_per_split: int = 0    # at most this many rendered pairs per evaluation split (0: all)


@dataclass(frozen=True)
class MatcherScale:
    # `small` finetunes the pretrained ALIKED LightGlue cut at 3 layers (stage 1 for free; a
    # superglue trained from scratch here stays far below it) so that ~8 variants train in
    # minutes each on 2 CPU cores; `paper` is the paper's SuperGlue (D=256, 9 pairs). dim, heads,
    # keypoint_encoder and sinkhorn_iterations apply to superglue (lightglue: D=256, 4 heads).
    # The descriptor size follows `features.extractor`.
    backbone: str = "lightglue"      # "superglue" (the paper's) | "lightglue" (pretrained ALIKED)
    dim: int = 64
    layers: int = 3                  # self/cross pairs (lightglue: its first `layers` of 9)
    heads: int = 4
    keypoint_encoder: tuple[int, ...] = (32, 64)   # MLP_2D hidden widths (paper: 32, 64, 128, 256)
    sinkhorn_iterations: int = 20    # paper (SuperGlue): 100
    # Bound the 3D term (gate * LayerNorm, lfm3d.matcher.SignalEncoder): with our estimated NOCS
    # or depth the plain Eq. 3 term grew as large as the descriptors and training collapsed (no
    # match even at 10-120 deg); the paper (Eq. 3) has no gate.
    signal_gate: bool = True


@dataclass(frozen=True)
class TrainScale:
    homography_steps: int = 300
    stage1_steps: int = 300
    stage2_steps: int = 150
    batch_size: int = 8
    lr: float = 3e-4                 # stage 2 (finetuning); paper: 8e-5 at batch 56
    stage1_lr: float = 1e-3          # homography + stage 1, superglue from scratch
    # 3D branch lr / lr (paper: 1). On held-out 90-120 deg training pairs (shoe, rendered NOCS,
    # 150 steps) recall was 0.03 at x1, 0.14 at x10 and 0.54 at x30 with the gate.
    signal_lr_factor: float = 30.0
    grad_clip: float = 1.0           # gradient global-norm clipping (paper: none)
    stage2_trainable: str = "all"    # "all" | "3d_top" (3D branch + top layers only)
    top_layers: int = 1              # layer pairs trained with "3d_top"
    val_every: int = 100
    max_keypoints: int = 256         # per image in the training feature pairs (paper: 1024)
    bf16: bool = False               # stage-2 forward in bfloat16 autocast (`matcher.autocast`)
    # Every stage-2 matcher's validation set (pair split "val"): `val_pairs` 90-120 deg pairs per
    # category of the held-out training-range instances [val_instances), at the training pairs'
    # image size; no test instance, no instance of the signal networks (SignalScale.instance_start on).
    val_instances: tuple[int, int] = (900, 916)
    val_pairs: int = 64


@dataclass(frozen=True)
class SignalScale:
    # Defaults = `small`: NOCS and depth nets each ~10 CPU-minutes (rendering 8192 crops ~1.5,
    # 4500 steps at 0.105 s ~8; one thread), chosen by `studies/sweep_signalnet.py` (docs/studies.md).
    nocs_width: int = 16             # U-Net base channels
    depth_width: int = 16
    # Training data (lfm3d.signaldata): `train_crops` single rendered crops of
    # `instances / len(categories)` instances per category from instance_start + val_instances
    # on (NOCS: the class; depth: every seen class), and the validation crops (`val_crops`,
    # inference-like) of the held-out first `val_instances` of that range. Every pair set uses
    # instances below instance_start: the networks never see a test instance.
    instance_start: int = 1000
    instances: int = 512             # training instances, all categories together
    train_crops: int = 8192          # all categories together
    val_instances: int = 8
    val_crops: int = 256
    steps: int = 4500
    batch_size: int = 16
    image_size: int = 32             # network input (tight square crop around the mask)
    mults: tuple[int, ...] = (1, 2, 4, 8)  # U-Net channel multiplier per level (4x4 bottleneck)
    blocks: int = 1                  # residual blocks per level
    heads: int = 0                   # bottleneck self-attention heads (0 = none)
    lr: float = 2e-3
    loss: str = "l1"                 # NOCS loss (signalnet.nocs_loss)
    mask_head: bool = False          # NOCS net also predicts the object mask
    mask_input: bool = True          # grey out the crop's background (the mask is given)
    coord_input: bool = False        # add the crop's pixel coordinates to the input (CoordConv)
    eval_every: int = 500            # validation error every this many steps (train.json curve)
    eval_views: int = 64             # held-out views per evaluation (signal-noise table)
    eval_instance_views: int = 8     # views per unseen instance in the NOCS / depth evaluation
    # Load the committed release networks (models/, `make train` writes them) instead of
    # training: `make figures` at scale `release` trains no signal network.
    released: bool = False


# The signal networks' `release` recipe (~1 CPU-hour each): the `small` network with 4x the
# instances and crops and ~7x the steps, trained by `make train` and committed (models/).
RELEASE_SIGNALS = SignalScale(instances=2048, train_crops=32768, steps=30_000, eval_every=2500, released=True)


@dataclass(frozen=True)
class MatcherReleaseScale:
    """The release matchers (`make train`, committed under models/, loaded by `make figures`):
    `variants` (matchers.Variant names) trained for every seed in `seeds`, `one_seed_variants`
    for the first seed only, each on the pair sets of its classes (a generic variant: every
    seen class), `pairs` pairs a class (`DataScale.train_angle`) of its instances [instances),
    validated like every stage-2 matcher (`TrainScale.val_instances`); `variant_recipes` trains
    some variants by another recipe (other steps, another pair set)."""
    variants: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0, 1)
    one_seed_variants: tuple[str, ...] = ()
    instances: tuple[int, int] = (100, 164)
    pairs: int = 2048
    image_size: int = 256
    steps: int = 750                 # the schedule's length (`train.lr_factor` scales its phases with it)
    bf16: bool = False               # the forward in bfloat16 autocast (`TrainConfig.bf16`)
    patience: int = 0                # stop at the validation plateau (`TrainConfig.patience`; 0: all `steps`)
    # the share of the training pairs that are homography pairs of photos and textures, beside
    # the rendered `pairs` (`matchers.release_homography_config`): a guard of the pretrained
    # matcher's ability on real photos (studies/real_photo_recipe.py)
    homography_share: float = 0.0
    # the pretrained layers' rate (0: `TrainScale.lr`); the new 3D branch keeps its own rate,
    # `TrainScale.lr` x `signal_lr_factor` (studies/real_photo_recipe.py)
    lr: float = 0.0
    # (variant name, ((field, value), ...)) of the variants trained by another recipe than the
    # fields above say, e.g. ("SG-Finetuned (shoe)", (("steps", 1500),)): `of_variant` applies it.
    variant_recipes: tuple[tuple[str, tuple[tuple[str, object], ...]], ...] = ()
    # Load them from models/ (checked against their cards); False: train them on first use
    # into runs/ like every other variant (the smoke preset's tiny stand-ins).
    from_models: bool = False

    def __post_init__(self):
        if self.lr < 0:
            raise ValueError(f"lr must be >= 0 (0: the stage-2 rate), got {self.lr}")
        if not 0 <= self.homography_share < 1:
            raise ValueError(f"homography_share must be in [0, 1), got {self.homography_share}")
        both = set(self.variants) & set(self.one_seed_variants)
        if both:
            raise ValueError(f"{sorted(both)} are both in variants and one_seed_variants")
        stray = {name for name, _ in self.variant_recipes} - set(self.names)
        if stray:
            raise ValueError(f"variant_recipes names {sorted(stray)}, which are not released")
        fields = {f.name for f in dataclasses.fields(self)} - {"variants", "seeds", "one_seed_variants",
                                                              "variant_recipes", "from_models"}
        unknown = {k for _, recipe in self.variant_recipes for k, _ in recipe} - fields
        if unknown:
            raise ValueError(f"variant_recipes sets {sorted(unknown)}, which are not recipe fields {sorted(fields)}")

    @property
    def names(self) -> tuple[str, ...]:
        """Every released variant."""
        return self.variants + self.one_seed_variants

    def seeds_of(self, name: str) -> tuple[int, ...]:
        """The training seeds variant `name` is released for (none: not a release matcher)."""
        return self.seeds if name in self.variants else self.seeds[:1] if name in self.one_seed_variants else ()

    def steps_of(self, name: str) -> int:
        """The training steps (the schedule's length) of release matcher `name`."""
        return self.of_variant(name).steps

    def of_variant(self, name: str) -> MatcherReleaseScale:
        """This release recipe as `name` is trained: its own fields, no `variant_recipes`."""
        return dataclasses.replace(self, variant_recipes=(), **dict(dict(self.variant_recipes).get(name, ())))

    def releases(self) -> tuple[tuple[str, int], ...]:
        """(variant name, training seed) of every release matcher."""
        return tuple((name, seed) for name in self.names for seed in self.seeds_of(name))


# The shoe headline rows of Fig. 4 / Table 1, released with two training seeds; the camera
# (inverse depth) rows, the generic ones (every seen class's pair set) and the rendered-NOCS
# reference with one: every variant of Tables 1-4 and Fig. 4. The shoe ones train 1500 steps,
# the others 750 (held-out pairs, two training seeds: 1500 steps raised the NOCS matcher's
# test-regime recall +3.9 / +2.7 points and widened the NOCS gain; docs/studies.md "Which training
# pairs, how many steps"); each comparison's 2D and 3D rows keep one schedule.
RELEASE_MATCHERS = MatcherReleaseScale(
    variants=("SG-Finetuned (shoe)", "SG + NOCS (shoe)", "LFM-3D NOCS (shoe)"),
    one_seed_variants=("SG-Finetuned (camera)", "SG + MDE (camera)", "LFM-3D MDE (camera)", "SG-Finetuned (generic)",
                       "LFM-3D MDE (generic)", "LFM-3D NOCS (shoe, rendered NOCS)"),
    variant_recipes=tuple((name, (("steps", 1500),)) for name in (
        "SG-Finetuned (shoe)", "SG + NOCS (shoe)", "LFM-3D NOCS (shoe)", "LFM-3D NOCS (shoe, rendered NOCS)")),
    from_models=True)

# The next release of the matchers, staged into models/next/ a few a session when its matchers
# take longer than a session to train (`python -m lfm3d.experiments.release --next`; a model
# already there with its recipe's key is kept, not retrained; one the code no longer keys so,
# e.g. after an edit of lfm3d/matcher.py, lfm3d/train.py or experiments/matchers.py, is stale
# and retrained only with --retrain-stale: an edit there also orphans a half-trained run in
# runs/) and promoted together (their files moved to models/, its variant_recipes into
# RELEASE_MATCHERS) once all are there: every row of a comparison keeps one schedule.
# Pending: the seven shoe matchers on 4x the pairs (8192 of 256 instances instead of 2048 of 64;
# the 2048-pair runs fit their pairs by step ~1000, docs/studies.md), in bf16 (parity at 300 steps:
# studies/results/bf16_parity.md), each until its validation loss stops falling (6 validations,
# 600 steps, without a new lowest; the schedule's length 6000 steps), the weights of the lowest
# kept; the pretrained layers at lr 1e-4 and a quarter of homography pairs, the recipe that kept
# the pretrained matcher's ability on the temple ring in studies/real_photo_recipe.py (the
# rendered-NOCS reference without them: a photo has no rendered NOCS).
NEXT_SHOE_RECIPE = (("steps", 6000), ("instances", (100, 356)), ("pairs", 8192), ("bf16", True), ("patience", 6),
                    ("lr", 1e-4), ("homography_share", 0.25))
NEXT_RELEASE_MATCHERS = dataclasses.replace(RELEASE_MATCHERS, variant_recipes=tuple(
    (name, NEXT_SHOE_RECIPE) for name in ("SG-Finetuned (shoe)", "SG + NOCS (shoe)", "LFM-3D NOCS (shoe)")) + (
    ("LFM-3D NOCS (shoe, rendered NOCS)", tuple(f for f in NEXT_SHOE_RECIPE if f[0] != "homography_share")),))


@dataclass(frozen=True)
class Scale:
    name: str
    seed: int = 0
    data: DataScale = field(default_factory=DataScale)
    features: FeatureScale = field(default_factory=FeatureScale)
    matcher: MatcherScale = field(default_factory=MatcherScale)
    train: TrainScale = field(default_factory=TrainScale)
    signals: SignalScale = field(default_factory=SignalScale)
    matcher_release: MatcherReleaseScale = field(default_factory=MatcherReleaseScale)
    match_threshold: float | None = None   # the learned matchers' threshold in the tables (None: each model's own)

    def for_release_matcher(self, name: str) -> Scale:
        """This scale as release matcher `name` is trained and keyed (`MatcherReleaseScale.of_variant`)."""
        return dataclasses.replace(self, matcher_release=self.matcher_release.of_variant(name))


SCALES: dict[str, Scale] = {
    "smoke": Scale(
        name="smoke",
        data=DataScale(image_size=128, train_instances=2, test_instances=1, train_pairs=8,
                       test_pairs=4, pairs_per_shard=4, homography_pairs=8, band_pairs=5),
        features=FeatureScale(max_keypoints=128, extractor="sift", real_max_keypoints=256,
                              real_image_scale=0.5, real_pairs_per_band=1, eval_pairs_per_split=4),
        matcher=MatcherScale(backbone="lightglue", dim=32, layers=1, heads=2, keypoint_encoder=(16, 32),
                             sinkhorn_iterations=10),
        train=TrainScale(homography_steps=3, stage1_steps=3, stage2_steps=3, batch_size=2, val_every=3,
                         max_keypoints=128, val_instances=(900, 901), val_pairs=2),
        signals=SignalScale(nocs_width=4, depth_width=4, instances=2, train_crops=8, val_instances=1, val_crops=4,
                            steps=3, batch_size=2, image_size=32, eval_every=3, eval_views=4, eval_instance_views=2),
        # the release recipe at smoke size, trained on first use (tests load it from a temporary LFM3D_MODELS)
        matcher_release=dataclasses.replace(RELEASE_MATCHERS, instances=(100, 102), pairs=4, image_size=128, steps=3,
                                            variant_recipes=(), from_models=False),
    ),
    "small": Scale(name="small"),
    # The paper's regime as far as a 2-core CPU allows: the release signal networks and
    # matchers (loaded from models/, `make train` trains them), test renders at 512 px with 1024 keypoints per view, 16 test
    # instances per category (the same number of test pairs) for the bootstrap over instances.
    # The matchers keep all 9 of the pretrained LightGlue's layers: on the held-out training-range
    # pairs (studies/sweep_matcher_layers.py, same recipe) 9 layers reached by step 300 the
    # recall 3 layers end with at step 750, at higher precision.
    # The tables take matches at probability 0.005, not the training's 0.1: on the held-out
    # training-range pairs in the test regime (studies/sweep_match_threshold.py: the shoe,
    # camera and generic release matchers and the pretrained 2D one, each family on its classes'
    # pairs) it gave the highest mean of the families' mean Acc@15 (12.38 %, a tie with 0.01's
    # 12.31; 9.7 at 0.1): at 0.1 the finetuned 2D shoe matcher returned no match on 38 of the 64 shoe pairs.
    # It applies to every trained matcher and the pretrained 2D one.
    # Per unseen category 32 test pairs (2 an instance; the four pooled: 128 of 64 instances) and
    # 16 shoe pairs an angle band (1 a test instance) shorten `make figures` (65 min on a fresh
    # clone here, docs/timing.md).
    "release": Scale(name="release", data=DataScale(image_size=512, train_image_size=256, test_instances=16,
                                                    unseen_test_pairs=32, band_pairs=80),
                     features=FeatureScale(max_keypoints=1024), matcher=MatcherScale(layers=9), signals=RELEASE_SIGNALS,
                     matcher_release=RELEASE_MATCHERS, match_threshold=0.005),
    "paper": Scale(
        name="paper",
        data=DataScale(image_size=640, train_instances=300, test_instances=27,
                       train_pairs=100_000, test_pairs=1000, pairs_per_shard=256,
                       homography_pairs=100_000),
        features=FeatureScale(max_keypoints=1024, extractor="superpoint"),
        matcher=MatcherScale(backbone="superglue", dim=256, layers=9, heads=4,
                             keypoint_encoder=(32, 64, 128, 256), sinkhorn_iterations=100, signal_gate=False),
        train=TrainScale(homography_steps=900_000, stage1_steps=900_000, stage2_steps=750_000,
                         batch_size=56, lr=8e-5, stage1_lr=1e-4, signal_lr_factor=1.0, grad_clip=0.0, val_every=5000,
                         max_keypoints=1024),
        signals=SignalScale(nocs_width=104, depth_width=64, instances=320, train_crops=160_000, val_instances=7,
                            val_crops=1000, steps=300_000, batch_size=96, image_size=256, mults=(1, 2, 3, 4),
                            blocks=2, heads=4, lr=3e-4, eval_every=5000, eval_views=1000, eval_instance_views=40,
                            mask_input=False),  # NOCS U-Net: 28.4M parameters; 327 models x 500 renders
    ),
}


def get_scale(name: str | Scale) -> Scale:
    """The preset called `name` (a Scale passes through); unknown names are an error."""
    if isinstance(name, Scale):
        return name
    if name not in SCALES:
        raise ValueError(f"unknown scale {name!r}; choose one of {sorted(SCALES)}")
    return SCALES[name]


