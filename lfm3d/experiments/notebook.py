"""The first call of every notebook (kept apart from `nbrun`, which imports papermill)."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from .cache import REPO_ROOT
from .scales import Scale, get_scale


def notebook_setup(scale: str, output_dir: str | Path, seed: int = 0) -> tuple[Scale, Path]:
    """First call of every notebook: the validated preset, and the output folder (relative
    paths are taken from the repository root), created. Seeds numpy, random and torch (the
    notebook is the top of the program: the library itself never seeds global state)."""
    S = get_scale(scale)
    out = Path(output_dir)
    if not out.is_absolute():
        out = REPO_ROOT / out
    out.mkdir(parents=True, exist_ok=True)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    print(f"scale={S.name} seed={seed} output_dir={output_dir}")   # as given: no machine's path in an executed notebook
    return S, out
