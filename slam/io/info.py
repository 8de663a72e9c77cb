"""What `slam-app info` reports about a dataset folder."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from slam.config import DatasetConfig
from slam.io import open_dataset
from slam.types import Intrinsics


@dataclass(frozen=True)
class DatasetInfo:
    """Summary of an opened dataset: layout, size, rate, intrinsics, ground truth, problems."""

    path: str
    layout: str
    name: str
    frames: int
    listed_frames: int
    duration_s: float
    rate_hz: float
    width: int
    height: int
    intrinsics: Intrinsics
    intrinsics_source: str
    depth_scale: float
    frames_with_ground_truth: int
    ground_truth_source: str | None
    skipped: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_text(self) -> str:
        k = self.intrinsics
        gt = (
            f"{self.frames_with_ground_truth} of {self.frames} frames ({self.ground_truth_source})"
            if self.ground_truth_source
            else "none"
        )
        lines = [
            f"dataset      {self.path}",
            f"layout       {self.layout}",
            f"frames       {self.frames} (of {self.listed_frames} listed)",
            f"duration     {self.duration_s:.2f} s at {self.rate_hz:.2f} Hz",
            f"resolution   {self.width}x{self.height}",
            f"intrinsics   fx={k.fx:g} fy={k.fy:g} cx={k.cx:g} cy={k.cy:g}  [{self.intrinsics_source}]",
            f"depth scale  {self.depth_scale:g} units per metre",
            f"ground truth {gt}",
        ]
        if self.skipped:
            lines.append("skipped      " + ", ".join(f"{n} {why}" for why, n in self.skipped.items()))
        if self.problems:
            lines.append(f"problems     {len(self.problems)}")
            lines.extend(f"  - {p}" for p in self.problems)
        else:
            lines.append("problems     none")
        return "\n".join(lines)


def dataset_info(path: Path | str, config: DatasetConfig | None = None) -> DatasetInfo:
    """Open ``path`` and summarise it; raises DatasetError like :func:`open_dataset`."""
    ds = open_dataset(path, config)
    duration = float(ds.timestamps[-1] - ds.timestamps[0]) if len(ds) > 1 else 0.0
    return DatasetInfo(
        path=str(path),
        layout=ds.layout,
        name=ds.name,
        frames=len(ds),
        listed_frames=ds.total_records,
        duration_s=duration,
        rate_hz=ds.rate_hz,
        width=ds.intrinsics.width,
        height=ds.intrinsics.height,
        intrinsics=ds.intrinsics,
        intrinsics_source=ds.intrinsics_source,
        depth_scale=ds.depth_scale,
        frames_with_ground_truth=int(ds.has_ground_truth.sum()),
        ground_truth_source=str(ds.ground_truth_source) if ds.ground_truth_source else None,
        skipped=dict(ds.report.skipped),
        problems=list(ds.report.problems),
    )
