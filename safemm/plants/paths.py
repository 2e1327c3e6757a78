"""Where the MJCF models live: ``$SAFEMM_MODELS`` if set, else ``models/`` at the
repository root (editable install), else ``<prefix>/share/safemm/models`` (a regular
install ships them there)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["models_dir", "model_path"]


def models_dir() -> Path:
    """The directory of the MJCF models (module docstring for the search order).

    Raises
    ------
    FileNotFoundError
        If none of the candidates exists, naming them.
    """
    env = os.environ.get("SAFEMM_MODELS")
    candidates = [Path(env)] if env else []
    candidates += [
        Path(__file__).resolve().parents[2] / "models",
        Path(sys.prefix) / "share" / "safemm" / "models",
    ]
    for path in candidates:
        if path.is_dir():
            return path
    raise FileNotFoundError(
        "MJCF models directory not found; looked in "
        + ", ".join(str(p) for p in candidates)
        + " (set SAFEMM_MODELS, or install with pip install -e . from the repository)"
    )


def model_path(name: str | Path) -> Path:
    """Resolve a scene file: an existing path as given, else a name inside :func:`models_dir`.

    Raises
    ------
    FileNotFoundError
        Naming the path when the file does not exist.
    """
    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = models_dir() / path
    if not path.is_file():
        raise FileNotFoundError(f"MJCF scene file not found: {path}")
    return path
