# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 · Training the matchers — stage 1 and stage 2 of every variant (paper Sec. 3.2, 4.2)
#
# Stage 1 is the 2D matcher on homography and rendered pairs of every seen category (with the
# `lightglue` backbone the pretrained ALIKED LightGlue is stage 1). Stage 2 finetunes it per
# variant: 2D finetuned (class-specific, generic), +3D without PE and LFM-3D (NOCS for shoes,
# inverse depth for cameras), generic LFM-3D with depth. At scale `release` every variant is a
# committed release matcher (`make train`, models/; the shoe headline rows at two training
# seeds): their stored curves are drawn and they are retrained only with `retrain = True`. At
# `small` the variants are trained here on first use and cached under `runs/<scale>/matcher/`.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
retrain = False     # train the release matchers here and write them to models/ (`make train` does it; hours on 2 cores)
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import io, plots
from lfm3d.experiments import matchers, methods, models, release

stage1 = matchers.ensure_stage1(S)
print("stage 1:", stage1 or f"pretrained {S.matcher.backbone} weights (no stage-1 training)")
checkpoints = {v.name: matchers.ensure_variant(S, v) for v in matchers.all_variants()
               if not methods.is_released(S, v.name)}
for name, path in checkpoints.items():
    print(f"{name:28s} {path.relative_to(path.parents[2])}")
cards = {}   # the release matchers: their cards (models/), or trained here where the scale has none
for name, s in S.matcher_release.releases():
    variant, label = matchers.variant_by_name(name), f"{name} (release, seed {s})"
    if not S.matcher_release.from_models:
        checkpoints[label] = matchers.train_release_variant(S.for_release_matcher(name), variant, s)
    elif retrain:   # the recipe's runs/ folder (reused when already trained), written to models/
        cards[label] = release.release_matcher(S, variant, s)
    else:
        cards[label] = models.read_card(methods.release_name(variant, s))
for name, card in cards.items():
    print(f"{name:40s} {card['name']}: {card['steps']} steps, {card['train_cpu_s'] / 3600:.1f} CPU-h, "
          f"{card['machine']}, commit {str(card['commit'])[:7]}, sha256 {card['sha256'][:12]}")

# %% [markdown]
# ## Loss and validation curves
#
# Validation, for every stage-2 matcher: 90–120° pairs of held-out training-range instances
# (`TrainScale.val_instances`; never a test pair, never a test instance).

# %%
histories = {name: io.load_checkpoint(path)["history"] for name, path in checkpoints.items()}
histories.update({name: {"train": card["train_loss"], "val": card["curve"]} for name, card in cards.items()})
if stage1 is not None:
    histories = {"stage 1": io.load_checkpoint(stage1)["history"], **histories}
plots.save_figure(plots.training_curves_figure(histories, smooth=10), out / "training_curves.png")

# %%
rows = ["| model | steps | final val. loss | val. precision | val. recall |", "| --- | --- | --- | --- | --- |"]
for name, h in histories.items():
    last = h["val"][-1] if h.get("val") else {}
    steps = h["train"][-1]["step"] + 1 if h.get("train") else 0
    rows.append(f"| {name} | {steps} | {last.get('loss', float('nan')):.3f} | "
                f"{100 * last.get('precision', float('nan')):.1f} | {100 * last.get('recall', float('nan')):.1f} |")
table = "\n".join(rows) + "\n"
(out / "training_summary.md").write_text(table)
print(table)
