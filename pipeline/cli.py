"""The ``furnace`` command line: simulate, ingest, run, demo, evaluate, regions, serve, info,
compare, history.

Bad input exits with status 2 and one line on stderr (``error: WHERE: what``, WHERE the file
and line, the store or the option); a full disk, a failed furnace of a batch or an internal error
exit 1 with one line; ``--debug`` shows the traceback instead (docs/safety.md). ``-v`` logs
progress; ``-q`` prints only errors and each command's final summary line (no progress bars, no
tables); ``--version`` prints the installed version.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import sys
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from furnace_wall.storage.errors import FurnaceError, JobError, NoSpaceError

app = typer.Typer(
    name="furnace",
    help="Scaffolding and wearing maps of blast-furnace walls from laser scans (PTX, E57).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# tables stay readable when output goes to a file or a pipe (rich would assume 80 columns)
console = Console(width=None if sys.stdout.isatty() else 120)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 120)
STATE = {"debug": False, "quiet": False}


class ScanFormat(StrEnum):
    ptx = "ptx"
    e57 = "e57"
    e57_unstructured = "e57-unstructured"


class Preset(StrEnum):
    paper_none = "paper-none"
    paper_small = "paper-small"
    paper_large = "paper-large"
    furnace = "furnace"


SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", help="Dask scheduler address (tcp://host:8786), or 'threads' / 'sync' for "
    "Dask's local schedulers. Default: a local cluster, one worker a core "
    "(or DASK_SCHEDULER_ADDRESS).")]
SchedulerFileOpt = Annotated[str | None, typer.Option(
    "--scheduler-file", help="Attach to the cluster of this scheduler file.")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", min=1, help="Workers of the local cluster (default: one a core).")]
ReportOpt = Annotated[str | None, typer.Option(
    "--performance-report",
    help="Write Dask's HTML performance report to this file (needs the dashboard extra: bokeh).")]


def _show_version(value: bool) -> None:
    if value:
        from furnace_wall.pipeline.version import package_version

        console.print(f"furnace-wall {package_version()}", markup=False, highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress.")] = False,
    quiet: Annotated[bool, typer.Option(
        "--quiet", "-q", help="No progress bars or tables: only errors and the final summary line.")] = False,
    version: Annotated[bool, typer.Option(
        "--version", callback=_show_version, is_eager=True, help="Print the version and exit.")] = False,
) -> None:
    if verbose and quiet:
        raise typer.BadParameter("--verbose and --quiet exclude each other")
    STATE["debug"] = debug
    STATE["quiet"] = quiet
    level = logging.INFO if verbose else logging.ERROR if quiet else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def _progress(enabled: bool = True):  # noqa: ANN202
    from furnace_wall.pipeline.progress import StageProgress

    return StageProgress(err_console, enabled=enabled and not STATE["quiet"]
                         and not os.environ.get("FURNACE_NO_PROGRESS"))


def _runner(scheduler, scheduler_file, workers, progress, report=None):  # noqa: ANN001, ANN202
    from furnace_wall.pipeline.runner import Runner
    from furnace_wall.pipeline.tuning import tune_driver

    tune_driver(scheduler)  # the command's own process; the library leaves a caller's alone
    return Runner(scheduler, workers=workers, scheduler_file=scheduler_file, progress=progress,
                  performance_report=report)


@app.command()
def simulate(
    out: Annotated[Path, typer.Argument(help="Folder for scans/, truth.json and job.toml.")],
    preset: Annotated[Preset, typer.Option("--preset", "-p")] = Preset.furnace,
    seed: Annotated[int, typer.Option("--seed", "-s")] = 0,
    scale: Annotated[float, typer.Option("--scale", help="Size of the furnace (1 = 23 m high).")] = 1.0,
    points: Annotated[int | None, typer.Option("--points", help="Total points over all scans.")] = None,
    file_format: Annotated[ScanFormat, typer.Option(
        "--format", help="Scan files: PTX, structured E57 or unstructured E57.")] = ScanFormat.ptx,
    epochs: Annotated[int | None, typer.Option(
        "--epochs", min=2, help="Campaigns of one furnace, dated, under OUT/epoch-<k>/ "
        "(furnace preset), with OUT/change-truth.json.")] = None,
) -> None:
    """Simulate a scanned furnace: PTX or E57 files, the truth (truth.json) and a job file."""
    from furnace_wall.pipeline.simulate import write_simulation

    t0 = time.perf_counter()
    if epochs is not None:
        _simulate_epochs(out, preset.value, seed, scale, points, epochs, t0)
        return
    with _progress() as progress:
        files = write_simulation(out, preset=preset.value, seed=seed, scale=scale, points=points,
                                 progress=progress, file_format=file_format.value)
    if STATE["quiet"]:
        console.print(f"wrote {len(files.scans)} scan(s), {files.points:,} points, to {files.out} "
                      f"in {time.perf_counter() - t0:.1f} s", markup=False, highlight=False)
        return
    console.print(f"wrote {len(files.scans)} scan(s), {files.points:,} points, in "
                  f"{time.perf_counter() - t0:.1f} s")
    console.print(f"  scans  {files.out / 'scans'}\n  truth  {files.truth}\n  job    {files.job}")


def _simulate_epochs(out: Path, preset: str, seed: int, scale: float, points: int | None,
                     epochs: int, t0: float) -> None:
    from furnace_wall.pipeline.simulate import write_epochs

    with _progress() as progress:
        series = write_epochs(out, preset=preset, epochs=epochs, seed=seed, scale=scale,
                              points=points, progress=progress)
    console.print(f"wrote {len(series.epochs)} campaigns of {series.epochs[0].points:,} points "
                  f"in {time.perf_counter() - t0:.1f} s")
    for files in series.epochs:
        console.print(f"  job    {files.job}")
    console.print(f"  change truth  {series.change_truth}")


def _config(inputs: list[str], out: str | None, methods: str | None):  # noqa: ANN202
    from furnace_wall.pipeline.config import config_from_scans, load_job

    if len(inputs) == 1 and inputs[0].endswith(".toml"):
        cfg = load_job(inputs[0])
        changes = {}
        if out:
            changes["store"] = out
        if methods:
            from furnace_wall.pipeline.config import build_config

            data = {"job": {"scans": list(cfg.scans), "store": changes.get("store", cfg.store),
                            "methods": methods}}
            cfg = cfg.replace(methods=build_config(data, where="--methods").methods)
        return cfg.replace(**changes) if changes else cfg
    if not inputs:
        raise typer.BadParameter("give a job file (.toml) or scan files (PTX, E57)")
    if not out:
        raise typer.BadParameter("--out STORE is required with scan files")
    return config_from_scans(inputs, out, methods=methods.split(",") if methods else None)


def summary_line(summary, title: str) -> str:  # noqa: ANN001
    """One line for ``--quiet``: the title, the points, the regions per method and the time."""
    parts = [title]
    stats = summary.stats
    if isinstance(stats.get("points"), int):
        parts.append(f"{stats['points']:,} points")
    regions = {k[len("regions_"):]: v for k, v in stats.items()
               if k.startswith("regions_") and isinstance(v, int)}
    if regions:
        parts.append("regions " + ", ".join(f"{m} {n}" for m, n in regions.items()))
    if summary.skipped:
        parts.append("resumed " + "+".join(summary.skipped))
    parts.append(f"{sum(summary.times_s.values()):.1f} s")
    return ": ".join(parts[:2]) + "".join(f", {x}" for x in parts[2:])


def _print_summary(summary, title: str) -> None:  # noqa: ANN001
    if STATE["quiet"]:
        console.print(summary_line(summary, title), markup=False, highlight=False, soft_wrap=True)
        return
    table = Table(title=title, show_header=True, header_style="bold")
    table.add_column("what")
    table.add_column("value", justify="right")
    for key, value in summary.stats.items():
        if isinstance(value, int | float) and not isinstance(value, bool):
            table.add_row(key.replace("_", " "), f"{value:,}" if isinstance(value, int) else f"{value:.4g}")
    for stage, t in summary.times_s.items():
        table.add_row(f"time {stage}", f"{t:.2f} s")
    if summary.skipped:
        table.add_row("resumed (already done)", ", ".join(summary.skipped))
    console.print(table)


@app.command()
def ingest(
    scans: Annotated[list[str], typer.Argument(help="Scan files (PTX, E57), in job order.")],
    out: Annotated[str, typer.Option("--out", "-o", help="The furnace store to write.")],
    force: Annotated[bool, typer.Option("--force", help="Replace a store of another job.")] = False,
    scheduler: SchedulerOpt = None, scheduler_file: SchedulerFileOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Index and ingest scan files (PTX, E57) and slice them into sections (no maps)."""
    from furnace_wall.pipeline.inputs import check_job
    from furnace_wall.pipeline.job import run_job

    cfg = _config(scans, out, None)
    check_job(cfg, force=force)  # before a cluster starts (run_job checks again)
    with _progress() as progress, _runner(scheduler, scheduler_file, workers, progress) as runner:
        summary = run_job(cfg, runner, force=force, until="sections")
    _print_summary(summary, f"ingested into {cfg.store}")


@app.command()
def run(
    inputs: Annotated[list[str], typer.Argument(help="A job file (.toml) or scan files (PTX, E57).")],
    out: Annotated[str | None, typer.Option("--out", "-o", help="The furnace store.")] = None,
    methods: Annotated[str | None, typer.Option(
        "--methods", help="Comma-separated: nominal,strips,bspline,robust.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace a store of another job.")] = False,
    scheduler: SchedulerOpt = None, scheduler_file: SchedulerFileOpt = None,
    workers: WorkersOpt = None, performance_report: ReportOpt = None,
) -> None:
    """Run every stage: ingest, sections, fit, difference maps, regions."""
    from furnace_wall.pipeline.inputs import check_job
    from furnace_wall.pipeline.job import run_job

    cfg = _config(inputs, out, methods)
    check_job(cfg, force=force)  # before a cluster starts (run_job checks again)
    with _progress() as progress, _runner(scheduler, scheduler_file, workers, progress,
                                          performance_report) as runner:
        if runner.dashboard_link and not STATE["quiet"]:
            err_console.print(f"dashboard: {runner.dashboard_link}")
        summary = run_job(cfg, runner, force=force)
    _print_summary(summary, f"furnace store {cfg.store}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Working folder.")] = Path("furnace-demo"),
    points: Annotated[int | None, typer.Option(
        "--points", help="Simulated points (of each campaign with --epochs; default 3,000,000, "
        "300,000 with --epochs).")] = None,
    scale: Annotated[float | None, typer.Option(
        "--scale", help="Furnace size (default 0.5, 0.3 with --epochs).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Default 7 (1 with --epochs).")] = None,
    epochs: Annotated[int | None, typer.Option(
        "--epochs", help="Campaigns of one furnace two years apart (2-10): run, compare with "
        "the first, follow the regions, draw the history.")] = None,
    scheduler: SchedulerOpt = None, workers: WorkersOpt = None,
) -> None:
    """The embedded default: simulate a furnace, process it end to end, say what was found
    (with --epochs, several campaigns and the change between them)."""
    if epochs is not None:
        _demo_epochs(out, epochs, 1 if seed is None else seed, 0.3 if scale is None else scale,
                     300_000 if points is None else points, scheduler, workers)
        return
    from furnace_wall.pipeline.config import load_job
    from furnace_wall.pipeline.job import run_job
    from furnace_wall.pipeline.simulate import write_simulation

    with _progress() as progress:
        files = write_simulation(out, preset="furnace", seed=7 if seed is None else seed,
                                 scale=0.5 if scale is None else scale,
                                 points=3_000_000 if points is None else points,
                                 progress=progress)
        cfg = load_job(str(files.job))
        # the paper's first method beside the one that separates distortion from deterioration
        cfg = cfg.replace(methods=("nominal", "robust"))
        with _runner(scheduler, None, workers, progress) as runner:
            summary = run_job(cfg, runner, force=True)
    _print_summary(summary, "demo: simulated furnace")
    if not STATE["quiet"]:
        _demo_report(cfg, files)


def _demo_epochs(out: Path, epochs: int, seed: int, scale: float, points: int,  # noqa: ANN202
                 scheduler, workers):  # noqa: ANN001
    from furnace_wall.pipeline.demo_epochs import history_grid, run_epochs_demo
    from furnace_wall.pipeline.stages.compare_regions import row_line
    from furnace_wall.storage.changes import read_region_changes
    from furnace_wall.storage.store import FurnaceStore

    t0 = time.perf_counter()
    with _progress() as progress, _runner(scheduler, None, workers, progress) as runner:
        demo = run_epochs_demo(out, runner, epochs=epochs, seed=seed, scale=scale,
                               points=points, progress=progress)
    console.print(f"demo: {epochs} simulated campaigns of one furnace "
                  f"({time.perf_counter() - t0:.0f} s)")
    for change, info, score, rs in zip(demo.changes, demo.infos, demo.scores,
                                       demo.region_scores, strict=True):
        for line in _compare_lines(info):
            console.print(line)
        for row in read_region_changes(FurnaceStore.open(change), info["pair"]):
            console.print(row_line(row))
        console.print(
            f"  against the truth  true changes of 1 cm or more found "
            f"{score['patches_found']}/{score['patches_1cm']} "
            f"({100 * score['recall_1cm']:.1f} % of their cells), false significant "
            f"{100 * score['false_significant']:.2f} % of unchanged wall, median error "
            f"{1000 * score['median_error_m']:.2f} mm, transform "
            f"{1000 * score['transform_error_m']:.2f} mm / {score['transform_error_deg']:.4f} deg; "
            f"region status right for {rs['status_agree']}/{rs['eligible']} patches deep "
            f"enough to be regions")
    header, lines = history_grid(demo.history)
    table = Table(title="region history: largest depth (mm) at each campaign")
    for h in header:
        table.add_column(h)
    for line in lines:
        table.add_row(*line)
    console.print(table)
    for what, path in demo.files.items():
        console.print(f"  {what:<14} {path}")
    console.print("  view          furnace serve " + " ".join(demo.stores + demo.changes))


def _demo_report(cfg, files) -> None:  # noqa: ANN001
    from furnace_wall.pipeline.report import describe_results

    for line in describe_results(cfg.store, str(files.truth)):
        console.print(line)


@app.command()
def batch(
    manifest: Annotated[str, typer.Argument(help="A manifest (TOML) listing job files.")],
    summary: Annotated[str | None, typer.Option(
        "--summary", help="Write the summary JSON here (overrides the manifest).")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace stores of other jobs.")] = False,
    scheduler: SchedulerOpt = None, scheduler_file: SchedulerFileOpt = None,
    workers: WorkersOpt = None, performance_report: ReportOpt = None,
) -> None:
    """Many furnaces on one cluster at once, each to its own store, with a summary table."""
    import dataclasses

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from furnace_wall.pipeline.batch import check_manifest, load_manifest, run_batch

    m = load_manifest(manifest)
    if summary:
        m = dataclasses.replace(m, summary=summary)
    check_manifest(m)  # before the cluster starts: a batch that cannot finish well does not start
    bars = Progress(TextColumn("[bold]{task.fields[furnace]:<14}"), TextColumn("{task.description:<12}"),
                    BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err_console,
                    disable=STATE["quiet"] or bool(os.environ.get("FURNACE_NO_PROGRESS")))
    rows = {item.name: bars.add_task("waiting", total=1, furnace=item.name) for item in m.items}

    def update(name: str, stage: str, done: int, total: int) -> None:
        bars.update(rows[name], description=stage, completed=done, total=max(total, 1))

    with bars, _runner(scheduler, scheduler_file, workers, None, performance_report) as runner:
        if runner.dashboard_link and not STATE["quiet"]:
            err_console.print(f"dashboard: {runner.dashboard_link}")
        results = run_batch(m, runner, force=force, update=update)
    table = Table(title=f"batch {manifest}", header_style="bold")
    for col in ("furnace", "status", "points", "regions", "time", "error"):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, "[green]ok[/green]" if r.status == "ok" else "[red]failed[/red]",
                      f"{r.points:,}" if r.points is not None else "-",
                      str(r.regions) if r.regions is not None else "-", f"{r.seconds:.1f} s",
                      r.error or "")
    failed = [r for r in results if r.status != "ok"]
    if STATE["quiet"]:
        for r in failed:
            err_console.print(f"error: {r.name}: {r.error}", markup=False, highlight=False,
                              soft_wrap=True)
        console.print(f"batch {manifest}: {len(results) - len(failed)} of {len(results)} ok"
                      + (f", summary {m.summary}" if m.summary else ""), markup=False,
                      highlight=False, soft_wrap=True)
    else:
        console.print(table)
        if m.summary:
            console.print(f"summary: {m.summary}")
    if failed:
        raise typer.Exit(1)


@app.command()
def evaluate(
    store: Annotated[str, typer.Argument(help="A furnace store with maps.")],
    truth: Annotated[str, typer.Option("--truth", help="truth.json written by `furnace simulate`.")],
    methods: Annotated[str | None, typer.Option("--methods", help="Comma-separated (default: all maps).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    measured_only: Annotated[bool, typer.Option(
        "--measured-only", help="Score only the pixels points fell in (the map before it was "
        "filled between the points).")] = False,
) -> None:
    """Score the maps against the simulator's truth: recall, false alarms, depth error, verdict."""
    from furnace_wall.pipeline.evaluate import evaluate_store

    chosen = [m.strip() for m in methods.split(",")] if methods else None
    scores = evaluate_store(store, truth, chosen, measured_only=measured_only)
    if as_json:
        sys.stdout.write(json.dumps(scores, indent=1) + "\n")
        return
    table = Table(title=f"{store} against {truth}", header_style="bold")
    for col in ("method", "recall", "patches found", "false alarm", "depth error", "verdict",
                "paper's verdict", "regions matched", "area error", "volume error"):
        table.add_column(col)
    for method, s in scores["methods"].items():
        reg = s.get("regions")
        region_cells = ["-", "-", "-"] if reg is None else [
            f"{reg['matched']}/{reg['patches_past_depth']} +{reg['unmatched_regions']}",
            "-" if reg["area_error_median"] is None else f"{100 * reg['area_error_median']:.1f} %",
            "-" if reg["volume_error_median"] is None else f"{100 * reg['volume_error_median']:.1f} %",
        ]
        table.add_row(method, f"{s['recall']:.2f}", f"{s['found']} / {s['patches']}",
                      f"{100 * s['false_alarm']:.2f} %", f"{1000 * s['depth_error_m']:.1f} mm",
                      s["verdict"], s["paper_verdict"], *region_cells)
    console.print(table)
    console.print("verdict: every patch found and false alarms under 1 %; paper's verdict: every "
                  "patch found (the paper's Table 3 criterion)")
    if any(s.get("regions") for s in scores["methods"].values()):
        console.print("regions: patches deeper than the repair depth with a region of their kind "
                      "over their centre; area and volume errors are medians of |measured / true "
                      "- 1| against the truth's part of each patch past that depth; +N: regions "
                      "over no patch")


class TableFormat(StrEnum):
    csv = "csv"
    json = "json"
    parquet = "parquet"
    geojson = "geojson"


@app.command()
def regions(
    store: Annotated[str, typer.Argument(help="A furnace store with maps.")],
    method: Annotated[str, typer.Option("--method", "-m", help="Reference method.")] = "nominal",
    min_depth: Annotated[float | None, typer.Option(
        "--min-depth", help="Depth threshold, metres (default: the stored table's, 0.05).")] = None,
    fmt: Annotated[TableFormat, typer.Option(
        "--format", help="csv, json (records), parquet, or geojson (outlines in the map's "
        "theta_rad, z_m).")] = TableFormat.csv,
    output: Annotated[Path | None, typer.Option(
        "--output", "-o", help="Write here instead of standard output.")] = None,
    scheduler: SchedulerOpt = None, workers: WorkersOpt = None,
) -> None:
    """Deterioration regions: area, depths, volume, centroid and box of each, as CSV, JSON
    records or Parquet (one row a region, the columns of the store's regions table)."""
    from furnace_wall.pipeline.stages.regions import (
        compute_regions,
        format_regions,
        regions_settings,
        regions_table,
    )
    from furnace_wall.storage.integrity import check_store
    from furnace_wall.storage.store import FurnaceStore

    if min_depth is not None and not (math.isfinite(min_depth) and min_depth > 0):
        raise JobError(f"--min-depth: {min_depth} is not a depth: a finite number of metres > 0")
    st = FurnaceStore.open(store)
    check_store(st)
    if method not in st.methods():
        from furnace_wall.storage.errors import StoreError

        raise StoreError(f"{store}: no map for method {method!r} (maps: {st.methods()})")
    stored = "regions" in st.root and method in st.root["regions"]
    from_store = stored and (min_depth is None or abs(
        min_depth - regions_settings(st, method)["min_depth_m"]) < 1e-12)
    if fmt is TableFormat.geojson and not from_store:
        from furnace_wall.storage.errors import StoreError

        raise StoreError(f"{store}: outlines are traced from the stored regions' label image; "
                         "there is none at this depth (leave out --min-depth, or run the "
                         "regions stage)")
    if from_store:
        table = regions_table(st, method)
    else:
        with _runner(scheduler or "threads", None, workers, None) as runner:
            table = compute_regions(st, method, runner, min_depth if min_depth else 0.05)
    if fmt is TableFormat.parquet:
        from furnace_wall.storage.tables import regions_parquet

        data = regions_parquet(table)
    elif fmt is TableFormat.geojson:
        from furnace_wall.pipeline.outlines import regions_geojson

        data = (json.dumps(regions_geojson(st, method, table), allow_nan=False) + "\n").encode()
    else:
        text = format_regions(table, fmt.value)
        data = (text if text.endswith("\n") else text + "\n").encode()
    if output is not None:
        _write_output(output, data)
    else:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()


def _write_output(path: Path, data: bytes) -> None:
    """Write a table the user asked for, whole or not at all (a temporary file renamed)."""
    tmp = path.with_name(f".{path.name}.partial")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except OSError as exc:
        if tmp.parent.is_dir():
            tmp.unlink(missing_ok=True)
        raise JobError(f"{path}: cannot write the table: {exc.strerror or exc}") from None


@app.command()
def serve(
    stores: Annotated[list[str], typer.Argument(help="Furnace stores to serve (read-only).")],
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=1, max=65535)] = 8000,
    tokens: Annotated[str | None, typer.Option("--tokens", help="TOML file: [tokens] token = [furnace ids].")] = None,
    cors_origin: Annotated[list[str] | None, typer.Option(
        "--cors-origin", help="Let pages of this origin (scheme://host[:port], or *) read the "
        "API from a browser; repeatable. Default: no CORS headers.")] = None,
) -> None:
    """Stream the maps: tile server and browser viewer (http://HOST:PORT/)."""
    from furnace_wall.pipeline.server.app import ServerConfig, create_app, run_app

    config = ServerConfig(cors_origins=tuple(cors_origin or ()))
    # the stores and the tokens file are read before anything is said to listen
    server = create_app(stores, tokens, config=config)
    if not STATE["quiet"]:
        err_console.print(f"serving {len(stores)} store(s) on http://{host}:{port}/")
    run_app(server, host, port, config=config)


@app.command()
def compare(
    baseline: Annotated[str, typer.Argument(help="The earlier campaign's furnace store.")],
    current: Annotated[str, typer.Argument(help="The later campaign's furnace store.")],
    out: Annotated[str, typer.Option("--out", "-o", help="The change store to write.")],
    method: Annotated[str, typer.Option(
        "--method", "-m", help="The baseline's reference both are measured against.")] = "robust",
    cell: Annotated[float, typer.Option("--cell", help="Change cell side, metres.")] = 0.05,
    registration: Annotated[float | None, typer.Option(
        "--registration", help="Registration uncertainty along the normal, metres (default: "
        "from the alignment).")] = None,
    normal_lod: Annotated[bool, typer.Option(
        "--normal-lod", help="M3C2's 1.96 in the level of detection (default: Student's t for "
        "each cell's points).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace a change store.")] = False,
    scheduler: SchedulerOpt = None, scheduler_file: SchedulerFileOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Change between two campaigns: align the current to the baseline, map the change with
    its level of detection, and say what happened to each region (new, grown, stable, shrunk,
    repaired)."""
    from furnace_wall.pipeline.stages.compare import run_compare

    t0 = time.perf_counter()
    with _progress() as progress, _runner(scheduler, scheduler_file, workers, progress) as runner:
        info = run_compare(baseline, current, out, runner, method=method, cell_m=cell,
                           registration_m=registration, student=not normal_lod, force=force)
    for line in _compare_lines(info):
        console.print(line)
    for line in _region_lines(out, info):
        console.print(line)
    console.print(f"  store  {out}  ({time.perf_counter() - t0:.1f} s)")


def _region_lines(out: str, info: dict) -> list[str]:
    """The region-change table, one line a row (growth in mm past its level of detection)."""
    if "skipped" in (info.get("regions") or {"skipped": ""}):
        return []
    from furnace_wall.pipeline.stages.compare_regions import row_line
    from furnace_wall.storage.changes import read_region_changes
    from furnace_wall.storage.store import FurnaceStore

    rows = read_region_changes(FurnaceStore.open(out), info["pair"])
    return [row_line(r) for r in rows]


def _compare_lines(info: dict) -> list[str]:
    t, a = info["transform"], info["alignment"]
    shift = ", ".join(f"{v * 1000:.1f}" for v in t["shift_at_axis_m"])
    lines = [f"pair {info['pair']}",
             f"  transform  rotation {t['rotation_deg']:.4f} deg (about the axis "
             f"{t['turn_about_axis_deg']:.4f} deg), axis point moved ({shift}) mm",
             f"  residual   {a['sigma_m'] * 1000:.2f} mm robust sigma, {a['rms_m'] * 1000:.2f} mm "
             f"rms over {a['weighted_points']:,} of {a['points']:,} points, "
             f"{a['iterations']} iterations",
             f"  change     {info['cells_significant']:,} of {info['cells_observed']:,} cells "
             f"significant ({100 * info['significant_share']:.2f} %), level of detection "
             f"from the registration {info['registration_median_m'] * 1000:.2f} mm (median)"]
    if info.get("years"):
        lines.append(f"  dates      {info['dates'][0]} to {info['dates'][1]} "
                     f"({info['years']:.2f} years): rate in m/year stored")
    regions = info.get("regions") or {}
    if "skipped" in regions:
        lines.append(f"  regions    not matched: {regions['skipped']}")
    elif regions:
        from furnace_wall.pipeline.stages.compare_regions import counts_line

        lines.append(f"  regions    {regions['baseline_regions']} baseline, "
                     f"{regions['current_regions']} current: {counts_line(regions)}")
    return lines


class HistoryFormat(StrEnum):
    csv = "csv"
    json = "json"


@app.command()
def history(
    stores: Annotated[list[str], typer.Argument(
        help="Furnace stores of campaigns of one furnace (put in date order).")],
    method: Annotated[str, typer.Option(
        "--method", "-m", help="The reference whose regions are followed.")] = "robust",
    fmt: Annotated[HistoryFormat, typer.Option(
        "--format", help="csv, or json (records).")] = HistoryFormat.csv,
    output: Annotated[Path | None, typer.Option(
        "--output", "-o", help="Write the table here instead of standard output.")] = None,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Also draw each region's depth against date into this PNG "
        "(needs matplotlib).")] = None,
    scheduler: SchedulerOpt = None, workers: WorkersOpt = None,
) -> None:
    """Regions through N campaigns: one row per region and campaign (track, date, area,
    depths, volume), as CSV or JSON records, and optionally a PNG of depth against date."""
    from furnace_wall.pipeline.history import format_history, region_history

    if plot is not None:
        # matplotlib's absence said before the work
        import importlib.util

        if importlib.util.find_spec("matplotlib") is None:
            from furnace_wall.storage.errors import StoreError

            raise StoreError("--plot needs matplotlib (pip install matplotlib, or "
                             "'furnace-wall[plots]')")
    with _runner(scheduler or "threads", None, workers, None) as runner:
        rows, _info = region_history(stores, runner, method=method)
    data = format_history(rows, fmt.value).encode()
    if plot is not None:
        from furnace_wall.storage.plots import history_png

        _write_output(plot, history_png(rows, title=f"region depth, {method} reference"))
    if output is not None:
        _write_output(output, data)
    else:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()


@app.command()
def info(store: Annotated[str, typer.Argument(help="A furnace store.")]) -> None:
    """What a store holds."""
    from furnace_wall.pipeline.report import store_info

    for line in store_info(store):
        console.print(line)


def main() -> None:
    """Entry point: runs the app, turning the service's errors into one line and exit 2."""
    try:
        code = app(standalone_mode=False)
        if isinstance(code, int) and code:
            sys.exit(code)
    except FurnaceError as exc:
        if STATE["debug"]:
            raise
        err_console.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(1 if isinstance(exc, NoSpaceError) else 2)
    except typer.Abort:
        err_console.print("aborted")
        sys.exit(130)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    except Exception as exc:  # usage errors (click's, as vendored by typer) and exits
        if hasattr(exc, "show") and hasattr(exc, "exit_code"):
            exc.show()
            sys.exit(2)
        code = getattr(exc, "exit_code", None)
        if type(exc).__name__ == "Exit" and code is not None:
            sys.exit(code)
        if STATE["debug"]:
            raise
        _internal_error(exc)


#: errors of the machine, not of the input: exit 1, and the same command resumes once mended
_SPACE = {errno.ENOSPC, errno.EDQUOT}


def _internal_error(exc: BaseException) -> None:
    """One line for an error that is not the input's (exit 1): a full disk, or a bug."""
    if isinstance(exc, OSError) and exc.errno in _SPACE:
        where = exc.filename or "store"
        err_console.print(f"error: {where}: no space left on the device; free some and run the "
                          "same command again to resume", markup=False, highlight=False,
                          soft_wrap=True)
    else:
        err_console.print(f"error: internal error: {type(exc).__name__}: {exc} (run with --debug "
                          "for the traceback)", markup=False, highlight=False, soft_wrap=True)
    sys.exit(1)


if __name__ == "__main__":
    main()
