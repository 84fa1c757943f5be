"""Where the real recordings live: ``../shared/data`` beside the checkout, or ``$BAYES_CLIFF_DATA``."""

from __future__ import annotations

import os
from pathlib import Path


def shared_data_dir() -> Path:
    """The folder with the real datasets (may not exist: callers say so and fall back)."""
    env = os.environ.get("BAYES_CLIFF_DATA")
    if env:
        return Path(env)
    repo = Path(__file__).resolve().parents[2]  # bayes_cliff/data/paths.py -> the checkout
    for base in (Path.cwd(), repo):
        candidate = base.parent / "shared" / "data"
        if candidate.is_dir():
            return candidate
    return repo.parent / "shared" / "data"
