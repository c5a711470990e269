"""What every command line of the package shares: a bad argument is one line on stderr naming
it and what is wrong, and exit code 2 (argparse's own errors included), checked before any
compute; argument types for seeds and scales.
"""
from __future__ import annotations

import argparse
import sys

SEED_LIMIT = 2 ** 32    # numpy's seed range


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line `prog: --option: what is wrong` (no usage block) and
    exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message.removeprefix('argument ')}\n")


def fail(prog: str, message: str) -> int:
    """Print the one-line error `prog: message` on stderr; returns the exit code 2."""
    print(f"{prog}: {message}", file=sys.stderr)
    return 2


def seed(text: str) -> int:
    """A seed or instance number: an integer in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"must lie in [0, 2**32), got {text}")
    return value


def scale(text: str) -> str:
    """The name of a preset of `lfm3d.experiments.scales`."""
    from .experiments.scales import SCALES
    if text not in SCALES:
        raise argparse.ArgumentTypeError(f"unknown scale {text!r}; choose one of {', '.join(sorted(SCALES))}")
    return text
