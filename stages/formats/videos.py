"""The per-video layout every per-video artifact shares: one subfolder per video id."""

from __future__ import annotations

from pathlib import Path


def videos_of(root: Path) -> list[str]:
    """The video ids a per-video artifact folder holds."""
    return sorted(p.name for p in Path(root).iterdir() if p.is_dir() and not p.name.startswith("."))
