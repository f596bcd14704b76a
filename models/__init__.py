"""Shipped ONNX detector weights, their model card, and the code that trains and exports them."""

from __future__ import annotations


def train_extra_missing(command: str) -> bool:
    """True (and says what to install, on stderr) when torch, the `train` extra, is not
    importable; the training commands then return 2."""
    import sys

    try:
        import torch  # noqa: F401
    except ImportError:
        print(f"companion {command} needs the train extra: pip install -e '.[train]'", file=sys.stderr)
        return True
    return False
