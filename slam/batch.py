"""`slam-app batch`: many datasets (and noisy-odometry seeds) at once, on Ray or one after another.

One task per dataset runs :func:`slam.compare.compare_modes` into ``OUT/<name>/``, the same code
path as ``slam-app compare``; with an experiment, every seed of the noisy-odometry experiment is
a task too (``OUT/<name>/noisy-odometry/seed-<k>/``). This is the only module that knows Ray:
the tasks themselves (:func:`run_task`) are plain functions, and without Ray (or with
``serial=True``) they run one after another in this process with the same results.

Output folder:
- ``<name>/``: the dataset's compare folder (comparison.json, report.html, one run folder per
  mode) and ``task.json``, written last, which marks the task complete: a rerun of the same
  batch (same dataset, config, modes, mesh) skips it and reads its figures from there;
- ``batch.json``: ``datasets`` -> name -> ``dataset`` (the path), ``status`` (``done``,
  ``error``, ``running``, ``pending``, ``cancelled``), ``error`` (the message), ``seconds``,
  ``reused`` (true when a rerun skipped it), ``modes`` (mode -> the comparison.json figures
  ``ate_rmse``, ``ate_tracking_only``, ``verified``, ``verified_true``, ``verified_false``,
  ``accepted``, ``accepted_false``, ``loop_precision``, ``loop_recall``,
  ``candidate_average_precision``, ``time_s``), ``report`` (its report.html, relative), and
  with an experiment ``noisy_odometry`` (mode -> mean APE over the seeds done, ``seeds`` done);
  ``mean_ate_ratio_to_none`` (mode -> the mean over datasets of the mode's ATE / none's ATE);
  rewritten as each task ends, so an interrupted batch keeps what finished;
- ``batch.md`` and ``report.html``: one table across datasets with links to each report;
- ``batch.log``: the driver's log; ``ray-session`` (a link to Ray's session folder, with the
  workers' logs) when Ray ran the tasks.
"""

from __future__ import annotations

import hashlib
import html
import json
import logging
import os
import socket
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

from slam.compare import format_cell, markdown_table, parse_modes
from slam.config import SlamConfig, dump_config
from slam.errors import SlamError
from slam.io.atomic import atomic_write_text

log = logging.getLogger(__name__)

EXPERIMENTS = ("noisy-odometry",)
# The comparison.json figures a batch summary keeps per mode.
FIGURES = ("ate_rmse", "ate_tracking_only", "verified", "verified_true", "verified_false", "accepted",
           "accepted_false", "loop_precision", "loop_recall", "candidate_average_precision", "time_s")
TASK_FILE = "task.json"
RAY_HINT = "install Ray with `pip install 'slam-app[cluster]'` (install.sh does) to run tasks in parallel"


@dataclass(frozen=True)
class BatchTask:
    """One unit of work: a dataset's comparison, or one seed of its noisy-odometry experiment."""

    name: str                      # the dataset's folder name under the batch output
    dataset: str                   # absolute path of the dataset folder
    out_dir: str                   # where this task writes (absolute)
    config: SlamConfig
    modes: tuple[str, ...]
    mesh: bool = True
    seed: Optional[int] = None     # None: compare; k: noisy-odometry seed k

    @property
    def key(self) -> str:
        return self.name if self.seed is None else f"{self.name}/seed-{self.seed}"

    def fingerprint(self) -> str:
        """What makes two tasks the same work: a rerun skips a task whose fingerprint is unchanged."""
        text = "\n".join([self.dataset, ",".join(self.modes), str(self.mesh), str(self.seed), dump_config(self.config)])
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class BatchResult:
    out_dir: Path
    summary: dict
    table: str
    files: dict[str, Path] = field(default_factory=dict)


def dataset_paths(datasets: Iterable[str | Path], list_file: Optional[Path] = None) -> list[Path]:
    """The datasets named on the command line and in ``list_file`` (one path a line, ``#``
    comments, paths relative to the list file's folder), absolute, in order, without repeats."""
    paths = [Path(d) for d in datasets]
    if list_file is not None:
        list_file = Path(list_file)
        try:
            lines = list_file.read_text().splitlines()
        except OSError as exc:
            raise SlamError(f"cannot read the dataset list {list_file}: {exc.strerror or exc}") from None
        for line in lines:
            line = line.split("#", 1)[0].strip()
            if line:
                path = Path(line).expanduser()
                paths.append(path if path.is_absolute() else list_file.parent / path)
    out: list[Path] = []
    for path in paths:
        path = Path(os.path.abspath(path))
        if path not in out:
            out.append(path)
    if not out:
        raise SlamError("no dataset given: name dataset folders or pass --list FILE (one folder a line)")
    return out


def make_tasks(datasets: list[Path], out_dir: Path, config: SlamConfig, modes: list[str], mesh: bool = True,
               experiment: Optional[str] = None, seeds: Optional[int] = None) -> list[BatchTask]:
    """One compare task per dataset, plus one task per experiment seed; folder names unique."""
    if experiment is not None and experiment not in EXPERIMENTS:
        raise SlamError(f"unknown experiment {experiment!r}; known: {', '.join(EXPERIMENTS)}")
    if seeds is not None and experiment is None:
        raise SlamError("--seeds needs --experiment noisy-odometry")
    out_dir = Path(os.path.abspath(out_dir))
    names: list[str] = []
    tasks = []
    noise = config.experiment.noisy_odometry
    n_seeds = seeds if seeds is not None else noise.seeds
    if n_seeds < 1:
        raise SlamError("--seeds must be at least 1")
    from slam.pipeline import check_out_dir

    for path in datasets:
        check_out_dir(out_dir, path)
        name = path.name or "dataset"
        if name in names:
            k = 2
            while f"{name}-{k}" in names:
                k += 1
            name = f"{name}-{k}"
        names.append(name)
        tasks.append(BatchTask(name, str(path), str(out_dir / name), config, tuple(modes), mesh))
        if experiment is not None:
            for seed in range(noise.first_seed, noise.first_seed + n_seeds):
                seed_config = config.model_copy(update={"experiment": config.experiment.model_copy(update={
                    "noisy_odometry": noise.model_copy(update={"first_seed": seed, "seeds": 1})})})
                tasks.append(BatchTask(name, str(path), str(out_dir / name / experiment / f"seed-{seed}"),
                                       seed_config, tuple(modes), mesh, seed))
    return tasks


def run_task(task: BatchTask) -> dict:
    """Run one task; never raises for a failing dataset: the error comes back as the result.

    The result: ``key``, ``status`` (``done`` / ``error``), ``error``, ``seconds``, and the
    figures (``modes`` for a comparison, ``noisy_odometry`` for a seed). A completed task also
    writes them to ``<out_dir>/task.json``, which :func:`completed` reads on a rerun.
    """
    start = time.perf_counter()
    result: dict = {"key": task.key, "name": task.name, "seed": task.seed, "dataset": task.dataset,
                    "fingerprint": task.fingerprint(), "status": "error", "error": None}
    try:
        result.update(_run(task))
        result["status"] = "done"
    except KeyboardInterrupt:
        raise
    except SlamError as exc:
        result["error"] = str(exc)
    except Exception as exc:  # a bug or a library failure: the message and where, not a lost batch
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        result["error"] = f"{type(exc).__name__}: {exc} (at {Path(frame.filename).name}:{frame.lineno})"
        log.debug("task %s failed", task.key, exc_info=True)
    result["seconds"] = round(time.perf_counter() - start, 3)
    if result["status"] == "done":
        atomic_write_text(Path(task.out_dir) / TASK_FILE, json.dumps(result, indent=2))
    return result


def _run(task: BatchTask) -> dict:
    from slam.io import open_dataset

    dataset_dir, out_dir = Path(task.dataset), Path(task.out_dir)
    if not dataset_dir.exists():
        raise SlamError(f"dataset folder {dataset_dir} does not exist on {socket.gethostname()} (on a cluster every "
                        f"node must see the same paths, e.g. on a shared file system)")
    if not out_dir.is_dir():  # the driver made it before submitting: missing means another file system
        raise SlamError(f"the task's output folder {out_dir} does not exist on {socket.gethostname()} (on a cluster "
                        f"-o must be a folder every node sees, e.g. on a shared file system)")
    dataset = open_dataset(dataset_dir, task.config.dataset)
    if task.seed is None:
        from slam.compare import compare_modes

        comparison = compare_modes(dataset, task.config, list(task.modes), out_dir, progress=False, mesh=task.mesh)
        return {"modes": {mode: {k: row.get(k) for k in FIGURES} for mode, row in comparison.rows.items()},
                "report": str(Path(comparison.files["report"]).relative_to(out_dir.parent))}
    from slam.experiment import noisy_odometry_experiment

    result = noisy_odometry_experiment(dataset, task.config, list(task.modes), out_dir, progress=False,
                                       real_odometry=False)
    table = result.tables["noisy_odometry"]
    return {"noisy_odometry": {mode: row["ape_mean"] for mode, row in table.items()}}


def completed(task: BatchTask) -> Optional[dict]:
    """The stored result of a task that finished with the same fingerprint, else None."""
    path = Path(task.out_dir) / TASK_FILE
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if result.get("status") != "done" or result.get("fingerprint") != task.fingerprint():
        return None
    return result


# -- the summary -------------------------------------------------------------------------------


def summarise(tasks: list[BatchTask], results: dict[str, dict], running: Iterable[str] = ()) -> dict:
    """batch.json's content from the tasks and the results so far (key -> run_task's result)."""
    running = set(running)
    datasets: dict[str, dict] = {}
    statuses: dict[str, list[str]] = {}
    for task in tasks:
        entry = datasets.setdefault(task.name, {"dataset": task.dataset, "status": "pending", "error": None,
                                                "seconds": 0.0, "reused": True, "modes": {}, "report": None})
        result = results.get(task.key)
        statuses.setdefault(task.name, []).append(
            result["status"] if result else ("running" if task.key in running else "pending"))
        entry["reused"] = entry["reused"] and bool(result and result.get("reused"))
        if result:
            entry["seconds"] = round(entry["seconds"] + result.get("seconds", 0.0), 3)
            if result.get("error"):
                entry["error"] = result["error"] if entry["error"] is None else f"{entry['error']}; {result['error']}"
        done = result is not None and result["status"] == "done"
        if task.seed is None:
            if done:
                entry["modes"], entry["report"] = result["modes"], result["report"]
        else:
            noisy = entry.setdefault("noisy_odometry", {"seeds": 0, "ape_mean": {}})
            if done:
                n = noisy["seeds"]
                for mode, ape in result["noisy_odometry"].items():
                    noisy["ape_mean"][mode] = (noisy["ape_mean"].get(mode, 0.0) * n + ape) / (n + 1)
                noisy["seeds"] = n + 1
    for name, entry in datasets.items():
        entry["status"] = min(statuses[name], key=_ORDER.index)
    return {"datasets": datasets, "mean_ate_ratio_to_none": mean_ate_ratios(datasets)}


# Which status a dataset shows when its tasks differ: the one a user must act on first.
_ORDER = ("error", "cancelled", "running", "pending", "done")


def mean_ate_ratios(datasets: dict[str, dict]) -> dict[str, dict]:
    """mode -> mean over the datasets with both figures of ATE(mode) / ATE(none), and their count."""
    ratios: dict[str, list[float]] = {}
    for entry in datasets.values():
        none = (entry.get("modes") or {}).get("none", {}).get("ate_rmse")
        if not none:
            continue
        for mode, row in entry["modes"].items():
            if row.get("ate_rmse") is not None:
                ratios.setdefault(mode, []).append(row["ate_rmse"] / none)
    return {mode: {"mean": sum(v) / len(v), "datasets": len(v)} for mode, v in ratios.items()}


def _modes_of(summary: dict) -> list[str]:
    modes: list[str] = []
    for entry in summary["datasets"].values():
        for mode in entry.get("modes") or {}:
            if mode not in modes:
                modes.append(mode)
    return modes


def table_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the table across datasets: status, each mode's ATE, error."""
    modes = _modes_of(summary)
    experiment = any("noisy_odometry" in e for e in summary["datasets"].values())
    noisy_modes: list[str] = []
    for entry in summary["datasets"].values():
        for mode in entry.get("noisy_odometry", {}).get("ape_mean", {}):
            if mode not in noisy_modes:
                noisy_modes.append(mode)
    header = ["dataset", "status", *[f"ATE {m} (m)" for m in modes], *[f"verified true/false {m}" for m in modes if m != "none"]]
    if experiment:
        header += [f"noisy APE {m} (m)" for m in noisy_modes] + ["seeds"]
    header += ["seconds", "error"]
    rows = []
    for name, entry in summary["datasets"].items():
        figures = entry.get("modes") or {}
        row = [name, entry["status"] + (" (reused)" if entry["status"] == "done" and entry.get("reused") else "")]
        row += [format_cell(figures.get(m, {}).get("ate_rmse")) for m in modes]
        row += [f"{figures[m].get('verified_true')}/{figures[m].get('verified_false')}" if m in figures else "–"
                for m in modes if m != "none"]
        if experiment:
            noisy = entry.get("noisy_odometry", {"ape_mean": {}, "seeds": 0})
            row += [format_cell(noisy["ape_mean"].get(m)) for m in noisy_modes] + [str(noisy["seeds"])]
        row += [f"{entry['seconds']:.1f}", _short(entry.get("error") or "").replace("|", "/")]
        rows.append(row)
    ratios = summary["mean_ate_ratio_to_none"]
    if ratios:
        mean = ["mean ATE / none's", ""] + [
            f"{ratios[m]['mean']:.3f} ({ratios[m]['datasets']})" if m in ratios else "–" for m in modes]
        rows.append(mean + [""] * (len(header) - len(mean)))
    return header, rows


def format_table(summary: dict) -> str:
    return markdown_table(*table_rows(summary))


def write_summary(out_dir: Path, summary: dict, meta: dict) -> dict[str, Path]:
    """batch.json, batch.md and report.html, each written atomically."""
    out_dir = Path(out_dir)
    data = {**meta, "updated": time.strftime("%Y-%m-%d %H:%M:%S"), **summary}
    table = format_table(summary)
    files = {"json": atomic_write_text(out_dir / "batch.json", json.dumps(data, indent=2)),
             "table": atomic_write_text(out_dir / "batch.md", f"# slam-app batch\n\n{_meta_text(meta)}\n\n{table}")}
    files["report"] = atomic_write_text(out_dir / "report.html", _html(summary, meta))
    return files


def _meta_text(meta: dict) -> str:
    parts = [f"modes {','.join(meta['modes'])}", f"backend {meta['backend']}"]
    if meta.get("experiment"):
        parts.append(f"experiment {meta['experiment']}")
    return "; ".join(parts) + ". ATE RMSE after SE(3) alignment; ratios are each mode's ATE over none's."


def _html(summary: dict, meta: dict) -> str:
    header, rows = table_rows(summary)
    names = list(summary["datasets"])
    body = []
    for k, row in enumerate(rows):
        cells = [html.escape(c) for c in row]
        if k < len(names):
            report = summary["datasets"][names[k]].get("report")
            if report:
                cells[0] = f'<a href="{html.escape(report)}">{cells[0]}</a>'
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    return (
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>slam-app batch</title>"
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child,th:first-child{text-align:left}"
        "</style></head><body>\n<h1>slam-app batch</h1>\n"
        f"<p>{html.escape(_meta_text(meta))} Each dataset links to its own report.</p>\n"
        f"<table id=\"batch\"><thead><tr>{head}</tr></thead><tbody>\n" + "\n".join(body) +
        "\n</tbody></table>\n</body></html>\n")


# -- running -------------------------------------------------------------------------------------


def run_batch(datasets: list[Path], out_dir: Path, config: SlamConfig, modes: list[str], mesh: bool = True,
              experiment: Optional[str] = None, seeds: Optional[int] = None, address: Optional[str] = None,
              cpus_per_task: float = 1.0, cpus: Optional[int] = None, serial: bool = False,
              progress: bool = True) -> BatchResult:
    """Run every task (skipping completed ones) and keep batch.json / batch.md / report.html current.

    ``address``: None for an embedded Ray on this machine (``cpus`` cores, default all), or
    ``auto`` / ``HOST:PORT`` for an existing cluster. Without Ray installed, or with
    ``serial``, the tasks run one after another in this process. Ctrl-C cancels what runs and
    keeps what finished (KeyboardInterrupt propagates after the summary is written).
    """
    modes = parse_modes(",".join(modes))
    if cpus_per_task <= 0:
        raise SlamError("--cpus-per-task must be positive")
    out_dir = Path(os.path.abspath(out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = make_tasks(datasets, out_dir, config, modes, mesh, experiment, seeds)
    for task in tasks:
        Path(task.out_dir).mkdir(parents=True, exist_ok=True)
    handler = _attach_log(out_dir / "batch.log")
    ray = None if serial else _import_ray(address)
    backend = "serial" if ray is None else ("ray" if address is None else f"ray at {address}")
    meta = {"out": str(out_dir), "modes": modes, "experiment": experiment, "backend": backend,
            "tasks": len(tasks)}
    results: dict[str, dict] = {}
    for task in tasks:
        done = completed(task)
        if done is not None:
            results[task.key] = {**done, "reused": True}
    todo = [t for t in tasks if t.key not in results]
    log.info("batch: %d datasets, %d tasks (%d complete from an earlier run) -> %s, backend %s",
             len({t.name for t in tasks}), len(tasks), len(tasks) - len(todo), out_dir, backend)
    write_summary(out_dir, summarise(tasks, results), meta)
    bar = _progress(len(tasks), len(tasks) - len(todo), progress)

    def started(running: list[str]) -> None:
        write_summary(out_dir, summarise(tasks, results, running), meta)
        if bar is not None:
            bar.set_postfix_str(_running_text(running))

    def finished(result: dict, running: list[str]) -> None:
        results[result["key"]] = result
        if result["status"] == "error":
            log.error("%s failed: %s", result["key"], _short(result["error"]))
        else:
            log.info("%s done in %.1f s", result["key"], result["seconds"])
        if bar is not None:
            bar.update(1)
        started(running)

    try:
        if ray is None:
            if not serial and todo:
                log.warning("Ray is not installed: the %d tasks run one after another in this process; %s",
                            len(todo), RAY_HINT)
            _run_serial(todo, finished, started)
        else:
            _run_ray(ray, todo, finished, address, cpus_per_task, cpus, out_dir, started)
    except KeyboardInterrupt:
        summary = summarise(tasks, results)
        for entry in summary["datasets"].values():
            if entry["status"] in ("pending", "running"):
                entry["status"] = "cancelled"
        write_summary(out_dir, summary, meta)
        log.warning("batch interrupted: %d of %d tasks finished; rerun the same command to do the rest",
                    len(results), len(tasks))
        raise
    finally:
        if bar is not None:
            bar.close()
        logging.getLogger("slam").removeHandler(handler)
        handler.close()
    summary = summarise(tasks, results)
    files = write_summary(out_dir, summary, meta)
    return BatchResult(out_dir, summary, format_table(summary), files)


def _running_text(running: list[str]) -> str:
    return ("running " + ", ".join(running)) if running else ""


def _run_serial(todo: list[BatchTask], finished: Callable, started: Callable) -> None:
    for task in todo:
        started([task.key])
        finished(run_task(task), [])


def _import_ray(address: Optional[str]):
    try:
        import ray
    except ImportError:
        if address is not None:
            raise SlamError(f"--address {address} needs Ray, which is not installed; {RAY_HINT}") from None
        return None
    return ray


def _run_ray(ray, todo: list[BatchTask], finished: Callable, address: Optional[str], cpus_per_task: float,
             cpus: Optional[int], out_dir: Path, started: Callable) -> None:
    """Submit as many tasks as the cluster has room for, collect them as they end."""
    if not todo:
        return
    started_here = not ray.is_initialized()
    if started_here:
        options = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        try:
            if address is None:
                ray.init(num_cpus=cpus or os.cpu_count() or 1, **options)
            else:
                ray.init(address=address, **options)
        except Exception as exc:
            where = f"the Ray cluster at {address}" if address else "a local Ray"
            hint = " (start one with `ray start --head`, see the README)" if address else ""
            raise SlamError(f"could not start {where}: {type(exc).__name__}: {exc}{hint}") from None
    try:
        _link_session(ray, out_dir)
        total = float(ray.cluster_resources().get("CPU", 1.0))
        if cpus_per_task > total:
            raise SlamError(f"--cpus-per-task {cpus_per_task:g} is more than the {total:g} CPUs Ray has")
        slots = max(1, int(total // cpus_per_task))
        remote = ray.remote(num_cpus=cpus_per_task, max_retries=0)(run_task)
        queue = list(todo)
        pending: dict = {}
        shown: list[str] = []
        try:
            while queue or pending:
                while queue and len(pending) < slots:
                    task = queue.pop(0)
                    pending[remote.remote(task)] = task
                running = [t.key for t in pending.values()]
                if running != shown:
                    started(running)
                    shown = running
                # a bounded wait, so that Ctrl-C reaches this loop within a second
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    task = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as exc:  # the worker died or Ray failed: an error row, not a lost batch
                        result = {"key": task.key, "name": task.name, "seed": task.seed, "dataset": task.dataset,
                                  "status": "error", "seconds": 0.0,
                                  "error": f"the task's worker failed: {type(exc).__name__}: {_first_line(exc)}"}
                    finished(result, [t.key for t in pending.values()])
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started_here:
            ray.shutdown()


def _short(message: str, width: int = 160) -> str:
    """A message's first line, cut to ``width`` characters (batch.json keeps it whole)."""
    line = message.strip().splitlines()[0] if message.strip() else ""
    return line if len(line) <= width else line[: width - 3] + "..."


def _first_line(exc: BaseException) -> str:
    lines = [line for line in str(exc).splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


def _link_session(ray, out_dir: Path) -> None:
    """OUT/ray-session -> Ray's session folder (its logs), when Ray says where it is."""
    try:
        from ray._private import worker as ray_worker  # no public API names the session folder

        session = Path(ray_worker._global_node.get_session_dir_path())
    except Exception:
        return
    link = out_dir / "ray-session"
    try:
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(session, target_is_directory=True)
    except OSError:
        log.debug("could not link %s to %s", link, session)


def _attach_log(path: Path) -> logging.Handler:
    """batch.log, appended to (a rerun adds to the first run's log)."""
    from slam.pipeline import attach_run_log

    return attach_run_log(path, mode="a", level=logging.INFO)


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="batch", unit="task")
