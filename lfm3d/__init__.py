"""LFM-3D: learnable sparse feature matching across wide baselines using 3D signals.

Importing the package selects headless EGL for OpenGL (pyrender) unless the user chose a
platform already: it must be set before OpenGL is first imported.
"""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"
