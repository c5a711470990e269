"""LFM-3D: learnable sparse feature matching across wide baselines using 3D signals.

Importing the package selects headless EGL for OpenGL (pyrender) unless the user chose a
platform already: it must be set before OpenGL is first imported.
"""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"


def __getattr__(name: str):
    """`lfm3d.load_matcher` and `lfm3d.match_images` (lfm3d.api), imported on first use:
    `import lfm3d` stays light (it only selects the OpenGL platform)."""
    if name in ("load_matcher", "match_images", "PhotoMatcher"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'lfm3d' has no attribute {name!r}")
