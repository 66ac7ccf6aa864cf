"""Export a trained model to a directory of its own (e.g. ``checkpoints/base``), replacing what was there."""

import os
import shutil
import uuid
from pathlib import Path


def export_model(model_dir: Path, destination: Path) -> Path:
    """Replace ``destination`` by a copy of ``model_dir``: nothing of an earlier export stays beside it.

    The copy is written to a sibling directory first and swapped in by renames, so an interrupted
    export leaves the previous one (or, between the two renames, the previous one as a hidden sibling).
    """
    destination = Path(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    staging = destination.with_name(f".{destination.name}.new-{tag}")
    previous = destination.with_name(f".{destination.name}.old-{tag}")
    try:
        shutil.copytree(model_dir, staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if destination.exists():
        os.replace(destination, previous)
    os.replace(staging, destination)
    shutil.rmtree(previous, ignore_errors=True)
    return destination
