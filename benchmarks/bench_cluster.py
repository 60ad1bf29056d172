"""The same batch of furnaces on the local cluster and on Slurm workers: Slurm's overhead.

    python benchmarks/bench_cluster.py [--furnaces 4] [--points 200000] [--repeats 1]

Both clusters have two single-threaded workers of one core: the project's local cluster
(``Runner(workers=2)``), and the Slurm recipe's cluster (deploy/slurm/furnace_batch.py's
``make_cluster``: two worker jobs of one core under ``adapt``). Each times the batch alone
(``run_batch``, every furnace written, cluster up before the clock starts) and, apart, the time
from asking for the cluster to two workers up; Slurm's overhead is the difference of each. Per
worker: peak RSS and points per second (all points of the batch / the batch's time / workers),
the figures to size a cluster with. Without ``--slurm-conf`` a one-node Slurm on loopback is
started for the run (needs root, Debian's slurm-wlm and munge: tests/deploy/slurm_node.py).
Results go to ``benchmarks/results/cluster.json``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # the repository

from common import WORK, median, worker_peak_rss_mb, write_results  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def simulated(points: int, seed: int, scale: float) -> Path:
    """A simulated furnace of about ``points`` points, made once and kept under benchmarks/work."""
    from furnace_wall.pipeline.simulate import write_simulation

    out = WORK / f"cluster-{points}-x{scale}-s{seed}"
    if not (out / "job.toml").exists():
        write_simulation(out, preset="furnace", seed=seed, scale=scale, points=points)
    return out


def recipe():  # noqa: ANN201
    spec = importlib.util.spec_from_file_location("furnace_batch", REPO / "deploy" / "slurm" / "furnace_batch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def write_manifest(folder: Path, jobs: list[Path]) -> Path:
    """One job file per furnace with its store under ``folder``, and the manifest of them all."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["[batch]", f"concurrency = {len(jobs)}"]
    for i, job in enumerate(jobs):
        text = job.read_text()
        base = job.parent
        out = []
        for line in text.splitlines():
            if line.startswith("store ="):
                line = f'store = "{folder / f"f{i}.zarr"}"'
            elif line.startswith("scans ="):
                line = line.replace('"scans/', f'"{base}/scans/')
            out.append(line)
        (folder / f"f{i}.toml").write_text("\n".join(out) + "\n")
        lines += ["", "[[furnace]]", f'name = "f{i}"', f'job = "f{i}.toml"']
    path = folder / "manifest.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def timed_batch(manifest_path: Path, runner) -> tuple[float, int]:  # noqa: ANN001
    from furnace_wall.pipeline.batch import load_manifest, run_batch

    m = load_manifest(str(manifest_path))
    t0 = time.perf_counter()
    results = run_batch(m, runner, force=True)
    seconds = time.perf_counter() - t0
    bad = [r for r in results if r.status != "ok"]
    if bad:
        raise SystemExit(f"error: {bad[0].name}: {bad[0].error}")
    return seconds, sum(r.points or 0 for r in results)


def run_local(manifest_path: Path) -> dict:
    from furnace_wall.pipeline.runner import Runner

    t0 = time.perf_counter()
    with Runner(None, workers=2) as runner:
        runner.client.wait_for_workers(2)
        up = time.perf_counter() - t0
        seconds, points = timed_batch(manifest_path, runner)
        rss = worker_peak_rss_mb(runner.client)
    return {"startup_s": round(up, 2), "batch_s": round(seconds, 2), "points": points, "worker_peak_rss_mb": rss}


def run_slurm(manifest_path: Path, logs: Path) -> dict:
    from furnace_wall.pipeline.runner import Runner

    mod = recipe()
    args = mod.build_parser().parse_args([str(manifest_path), "--interface", "lo", "--min-workers", "2",
                                          "--max-workers", "2", "--memory", "2GiB", "--walltime", "01:00:00",
                                          "--log-directory", str(logs)])
    t0 = time.perf_counter()
    cluster = mod.make_cluster(args)
    try:
        with Runner(cluster.scheduler_address) as runner:
            runner.client.wait_for_workers(2)
            up = time.perf_counter() - t0
            seconds, points = timed_batch(manifest_path, runner)
            rss = worker_peak_rss_mb(runner.client)
    finally:
        cluster.close()
    return {"startup_s": round(up, 2), "batch_s": round(seconds, 2), "points": points, "worker_peak_rss_mb": rss}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--furnaces", type=int, default=4)
    ap.add_argument("--points", type=int, default=200_000, help="points of each furnace")
    ap.add_argument("--scale", type=float, default=0.3)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--slurm-conf", default=None, help="an existing Slurm's slurm.conf (default: a one-node Slurm)")
    args = ap.parse_args()
    os.environ.setdefault("FURNACE_NO_PROGRESS", "1")

    jobs = [simulated(args.points, seed=21 + i, scale=args.scale) / "job.toml" for i in range(args.furnaces)]
    tmp = Path(tempfile.mkdtemp(prefix="bench-cluster-", dir=WORK))
    node = None
    try:
        if args.slurm_conf:
            os.environ["SLURM_CONF"] = args.slurm_conf
        else:
            from tests.deploy import slurm_node

            why = slurm_node.unavailable()
            if why:
                raise SystemExit(f"error: {why}")
            node = slurm_node.start(tmp / "slurm")
            os.environ.update(node.env)
        runs: dict[str, list[dict]] = {"local": [], "slurm": []}
        for r in range(args.repeats):
            # alternating, first one then the other, so that both see the machine's same hours
            for name in ("local", "slurm") if r % 2 == 0 else ("slurm", "local"):
                manifest = write_manifest(tmp / f"{name}-{r}", jobs)
                res = run_local(manifest) if name == "local" else run_slurm(manifest, tmp / f"logs-{r}")
                print(f"{name}: {res}", file=sys.stderr)
                runs[name].append(res)
        summary = {}
        for name, rs in runs.items():
            batch = median([x["batch_s"] for x in rs])
            points = rs[0]["points"]
            rss = [v for x in rs for v in x["worker_peak_rss_mb"].values()]
            summary[name] = {"batch_s": batch, "startup_s": median([x["startup_s"] for x in rs]),
                             "points_per_s_per_worker": round(points / batch / 2),
                             "worker_peak_rss_mb_max": max(rss)}
        summary["slurm_overhead"] = {
            "batch_s": round(summary["slurm"]["batch_s"] - summary["local"]["batch_s"], 2),
            "batch_ratio": round(summary["slurm"]["batch_s"] / summary["local"]["batch_s"], 3),
            "startup_s": round(summary["slurm"]["startup_s"] - summary["local"]["startup_s"], 2)}
        write_results("cluster", {
            "note": "a shared two-core machine under load from other work: compare the two clusters "
                    "of one run, not figures across runs",
            "furnaces": args.furnaces, "points_each": runs["local"][0]["points"] // args.furnaces,
            "workers": 2, "cores_per_worker": 1, "repeats": args.repeats,
            "runs": runs, "summary": summary})
    finally:
        if node is not None:
            node.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
