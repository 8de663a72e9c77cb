"""Typed, nested, closed configuration.

One pydantic model per component under one root, ``extra="forbid"`` at every level (a typo fails
loudly) and frozen (nothing is changed after construction). ``slam-app config`` prints the
defaults as YAML; every run folder gets the resolved config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from slam.errors import ConfigError


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DatasetConfig(_Closed):
    """How a dataset folder is read."""

    format: str = Field("auto", description="layout name, or 'auto' to guess it from the folder")
    stride: int = Field(1, ge=1, description="keep every n-th frame")
    first: int = Field(0, ge=0, description="first frame index (before the stride)")
    last: Optional[int] = Field(None, ge=0, description="last frame index, inclusive; none = end")
    max_depth: Optional[float] = Field(
        None, gt=0, description="depth beyond this many metres is set invalid; none = keep all"
    )
    depth_scale: Optional[float] = Field(
        None, gt=0, description="raw depth units per metre; none = the layout's default"
    )
    association_max_dt: float = Field(
        0.02, gt=0, description="max seconds between associated colour, depth and ground truth"
    )
    max_skipped_fraction: float = Field(
        0.1, ge=0, le=1, description="more unusable frames than this fraction is an error"
    )


class SlamConfig(_Closed):
    """The root config of a run."""

    seed: int = Field(0, description="seeds numpy, torch and open3d for repeatable runs")
    dataset: DatasetConfig = DatasetConfig()


def load_config(path: Path | None = None, overrides: list[str] | None = None) -> SlamConfig:
    """Load a YAML config (or the defaults) and apply ``key.sub=value`` overrides.

    Raises ConfigError naming the bad key or value.
    """
    data: dict[str, Any] = {}
    if path is not None:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} must hold a mapping at the top level")
    for item in overrides or []:
        _apply_override(data, item)
    try:
        return SlamConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, path)) from None


def dump_config(config: SlamConfig) -> str:
    """The config as YAML text (loadable by :func:`load_config`)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def _apply_override(data: dict[str, Any], item: str) -> None:
    if "=" not in item:
        raise ConfigError(f"--set expects key=value (e.g. dataset.stride=2), got {item!r}")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {item!r} has an empty key")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {item!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = yaml.safe_load(raw) if raw.strip() else None


def _format_validation_error(exc: ValidationError, path: Path | None) -> str:
    where = f" in {path}" if path else ""
    problems = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            problems.append(f"unknown key {loc!r} (see `slam-app config` for the valid keys)")
        else:
            problems.append(f"{loc}: {err['msg']}")
    return f"invalid config{where}: " + "; ".join(problems)
