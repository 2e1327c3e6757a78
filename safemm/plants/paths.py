"""Where the MJCF models live: ``models/`` at the repository root (editable install)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["models_dir", "model_path"]


def models_dir() -> Path:
    """The repository's ``models/`` directory.

    Raises
    ------
    FileNotFoundError
        If the directory does not exist (the package is not an editable checkout).
    """
    path = Path(__file__).resolve().parents[2] / "models"
    if not path.is_dir():
        raise FileNotFoundError(
            f"MJCF models directory {path} not found: safemm.plants expects the repository "
            "layout of an editable install (pip install -e .)"
        )
    return path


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
