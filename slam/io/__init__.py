"""Dataset readers (one contract, :class:`slam.io.base.RGBDDataset`), guessed from the layout.

``open_dataset(path)`` tries each registered layout's ``looks_like`` in order and opens the
first that matches; ``config.format`` (``--format``) forces one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from slam.config import DatasetConfig
from slam.errors import DatasetError
from slam.io import generic, icl_nuim, redwood, seven_scenes, tum
from slam.io.base import RGBDDataset


@dataclass(frozen=True)
class Layout:
    """A dataset layout: how to recognise it, how to open it, and what it looks like."""

    name: str
    looks_like: Callable[[Path], bool]
    open: Callable[[Path, DatasetConfig], RGBDDataset]
    tree: str


# Guessing order matters: a TUM folder also holds rgb/ + depth/ (generic would match), and a
# Redwood folder is a generic folder pair plus camera_intrinsic.json or a .log trajectory.
LAYOUTS: dict[str, Layout] = {
    "tum": Layout("tum", tum.looks_like, tum.open_tum, tum.LAYOUT_TREE),
    "icl_nuim": Layout("icl_nuim", icl_nuim.looks_like, icl_nuim.open_icl_nuim, icl_nuim.LAYOUT_TREE),
    "seven_scenes": Layout(
        "seven_scenes", seven_scenes.looks_like, seven_scenes.open_seven_scenes,
        seven_scenes.LAYOUT_TREE,
    ),
    "redwood": Layout("redwood", redwood.looks_like, redwood.open_redwood, redwood.LAYOUT_TREE),
    "generic": Layout("generic", generic.looks_like, generic.open_generic, generic.LAYOUT_TREE),
}


def expected_trees() -> str:
    """Every supported layout's folder tree, for error messages."""
    return "\n\n".join(f"[{layout.name}]\n{layout.tree}" for layout in LAYOUTS.values())


def guess_layout(root: Path) -> Layout:
    """The first layout whose files are present in ``root``; DatasetError if none is."""
    for layout in LAYOUTS.values():
        if layout.looks_like(root):
            return layout
    raise DatasetError(
        f"{root}: no known dataset layout found. Expected one of these trees "
        f"(or force one with --format):\n\n{expected_trees()}"
    )


def open_dataset(path: Path | str, config: DatasetConfig | None = None) -> RGBDDataset:
    """Open the dataset folder ``path``; the layout is guessed unless ``config.format`` names it.

    Raises DatasetError (with the expected folder trees) for a missing, empty or unknown folder.
    """
    config = config or DatasetConfig()
    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root}: no such folder")
    if not root.is_dir():
        raise DatasetError(f"{root}: is a file; give the dataset folder")
    if not any(root.iterdir()):
        raise DatasetError(f"{root}: the folder is empty. Expected one of:\n\n{expected_trees()}")
    if config.format == "auto":
        layout = guess_layout(root)
    else:
        if config.format not in LAYOUTS:
            raise DatasetError(
                f"unknown format {config.format!r}; choose one of: {', '.join(LAYOUTS)} (or auto)"
            )
        layout = LAYOUTS[config.format]
        if not layout.looks_like(root):
            raise DatasetError(f"{root}: does not look like the {layout.name} layout:\n{layout.tree}")
    return layout.open(root, config)
