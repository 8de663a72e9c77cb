"""The command line: parses, calls a library function, prints. Nothing else lives here.

Known errors (:class:`slam.errors.SlamError`) end as a one-line message and exit code 1;
``--verbose`` adds debug logging and tracebacks.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from pathlib import Path
from typing import Any, Callable

import click

from slam import __version__
from slam.config import DatasetConfig, SlamConfig, dump_config, load_config
from slam.errors import SlamError

log = logging.getLogger("slam")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s" if verbose else "%(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    # Third-party chatter stays quiet unless asked for.
    for noisy in ("matplotlib", "PIL", "numba"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _handle_errors(func: Callable[..., Any]) -> Callable[..., Any]:
    """Known errors -> one line on stderr, exit 1; Ctrl-C -> exit 130."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        ctx = click.get_current_context()
        try:
            return func(*args, **kwargs)
        except SlamError as exc:
            if ctx.obj and ctx.obj.get("verbose"):
                log.exception("failed")
            click.echo(f"error: {exc}", err=True)
            ctx.exit(1)
        except KeyboardInterrupt:
            click.echo("interrupted: outputs finished so far are kept", err=True)
            ctx.exit(130)

    return wrapper


def _dataset_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Options every command that reads a dataset shares; they override dataset.* in the config."""
    options = [
        click.option("--format", "fmt", default=None, help="force a layout (tum, icl_nuim, seven_scenes, redwood, generic)"),
        click.option("--stride", type=int, default=None, help="keep every n-th frame"),
        click.option("--first", type=int, default=None, help="first frame index"),
        click.option("--last", type=int, default=None, help="last frame index (inclusive)"),
        click.option("--max-depth", type=float, default=None, help="ignore depth beyond this (m)"),
        click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path), default=None, help="YAML config file"),
        click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="override a config value, e.g. dataset.stride=2"),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _resolve_config(config_file: Path | None, overrides: tuple[str, ...], **dataset: Any) -> SlamConfig:
    names = {"fmt": "format", "stride": "stride", "first": "first", "last": "last", "max_depth": "max_depth"}
    extra = [f"dataset.{names[k]}={v}" for k, v in dataset.items() if v is not None]
    return load_config(config_file, [*overrides, *extra])


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="slam-app")
@click.option("-v", "--verbose", is_flag=True, help="debug logging and full tracebacks")
@click.pass_context
def cli(ctx: click.Context, verbose: bool) -> None:
    """RGB-D SLAM with hierarchical topological loop closure."""
    ctx.ensure_object(dict)
    ctx.obj["verbose"] = verbose
    _setup_logging(verbose)


@cli.command("config")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path), default=None, help="resolve this file instead of the defaults")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="override a value")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None, help="write to this file instead of stdout")
@_handle_errors
def config_cmd(config_file: Path | None, overrides: tuple[str, ...], output: Path | None) -> None:
    """Print the (resolved) configuration as YAML; save it to start your own."""
    from slam.io.atomic import atomic_write_text

    text = dump_config(load_config(config_file, list(overrides)))
    if output:
        atomic_write_text(output, text)
        click.echo(f"wrote {output}")
    else:
        click.echo(text, nl=False)


@cli.command("info")
@click.argument("dataset_dir", type=click.Path(path_type=Path))
@_dataset_options
@click.option("--json", "as_json", is_flag=True, help="print JSON instead of text")
@_handle_errors
def info_cmd(dataset_dir: Path, config_file: Path | None, overrides: tuple[str, ...], as_json: bool, **dataset: Any) -> None:
    """Describe a dataset folder: layout, frames, rate, intrinsics, ground truth, problems."""
    from slam.io.info import dataset_info

    config = _resolve_config(config_file, overrides, **dataset)
    info = dataset_info(dataset_dir, config.dataset)
    click.echo(json.dumps(info.to_dict(), indent=2) if as_json else info.to_text())


@cli.command("synth")
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--scene", default="room", show_default=True, help="scene name (see --list)")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", "n_frames", type=int, default=None, help="number of frames (default: the scene's full trajectory)")
@click.option("--width", type=int, default=640, show_default=True)
@click.option("--height", type=int, default=480, show_default=True)
@click.option("--format", "layout", default="tum", show_default=True, help="layout to write: tum, icl_nuim, seven_scenes, redwood, generic")
@_handle_errors
def synth_cmd(out_dir: Path, scene: str, seed: int, n_frames: int | None, width: int, height: int, layout: str) -> None:
    """Render a synthetic RGB-D sequence with ground truth and loops into OUT_DIR."""
    from slam.synth import render_dataset

    result = render_dataset(out_dir, scene=scene, seed=seed, width=width, height=height,
                            n_frames=n_frames, layout=layout, progress=True)
    click.echo(
        f"rendered {result.n_frames} frames of scene {scene!r} (seed {seed}) at {width}x{height} "
        f"in {result.seconds:.1f} s ({result.frames_per_second:.1f} frames/s) -> {result.out_dir}"
    )


@cli.command("demo")
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/demo"), show_default=True)
@click.option("--scene", default="room", show_default=True)
@click.option("--frames", "n_frames", type=int, default=None, help="limit the number of frames")
@_handle_errors
def demo_cmd(out_dir: Path, scene: str, n_frames: int | None) -> None:
    """Render the built-in synthetic scene and run the main job on it."""
    from slam.io.info import dataset_info
    from slam.synth import render_dataset

    data_dir = out_dir / f"synth_{scene}"
    result = render_dataset(data_dir, scene=scene, seed=0, n_frames=n_frames, progress=True)
    click.echo(f"rendered {result.n_frames} frames ({result.frames_per_second:.1f} frames/s) -> {data_dir}")
    click.echo(dataset_info(data_dir, DatasetConfig()).to_text())


def main() -> None:
    """Console-script entry point."""
    cli(obj={})


if __name__ == "__main__":
    main()
