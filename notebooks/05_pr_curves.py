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
# # 05 · Match precision / recall — paper Fig. 4
#
# Pooled precision and recall of the matches on rendered held-out 90–120° test pairs while the
# confidence threshold sweeps [0, 1]: shoes with NOCS, cameras with inverse depth; the
# pretrained 2D matcher, the 2D finetuned one, + 3D without positional encoding, and LFM-3D;
# on shoes also the LFM-3D trained and tested with the rendered NOCS (the upper bound).
# The paper's two numbers (recall gain over the finetuned 2D model; precision at the finetuned
# model's maximum recall) with 95% bootstrap intervals over object instances.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import plots, report
from lfm3d.experiments import rows, tables

fig4 = tables.fig4_experiment(S, seed=seed)
plots.save_figure(plots.pr_curves_figure({split: r["curves"] for split, r in fig4.items()}), out / "fig4_pr_curves.png")

# %%
records = [rec for split, r in fig4.items() for rec in report.pr_records(r["rows"], "fig4", split, S.name, seed)]
report.update_results(out / "results.json", records)
table = "# Fig. 4: match precision / recall statistics\n\n" + "\n".join(
    f"## {split}\n\n" + tables.pr_markdown({split: r["rows"]}, rows.FIG4_SPLITS[split][0]) for split, r in fig4.items())
(out / "fig4.md").write_text(table)
print(table)
