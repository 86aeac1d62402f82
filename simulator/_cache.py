"""The simulator's cache of generated files (built-in objects, table, tray, hand)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["cache_root", "write_text_once"]


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """``cache_dir`` if given, else ``$ORBITGRASP_CACHE``, else ``~/.cache/orbitgrasp``."""
    if cache_dir is not None:
        return Path(cache_dir)
    root = os.environ.get("ORBITGRASP_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "orbitgrasp"


def write_text_once(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically unless it already holds exactly that."""
    if path.is_file() and path.read_text() == text:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path
