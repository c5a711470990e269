"""The experiment layer: what the notebooks call. The scale presets (`scales`), the one cache
rule (`cache`), the experiments' data and stored features (`datasets`), the trained 3D signal
estimators (`estimators`) and matchers (`matchers`; as evaluation methods: `methods`), the
models `lfm3d match` offers (`photos`), the catalogue of paper rows (`rows`), the paper's numbers
(`paper`), the table drivers (`tables`), RESULTS.md (`results`), the notebooks' first call
(`notebook`) and the notebook runner (`nbrun`).

The algorithm modules of `lfm3d` never import from here: they take explicit arguments and
never read a preset, a run folder or global random state.
"""
