"""Human-readable accounts of a store: ``furnace info`` and the demo's closing report."""

from __future__ import annotations

import json
import math
import posixpath
from collections.abc import Iterator

from rich.table import Table

from furnace_wall.storage import maps
from furnace_wall.storage.integrity import check_store
from furnace_wall.storage.store import FurnaceStore


def _segments_table(segments: list[dict]) -> Table:
    t = Table(title="segments (radius profile)", header_style="bold")
    for col in ("type", "z from (m)", "z to (m)", "parameters"):
        t.add_column(col)
    for s in segments:
        params = {k: v for k, v in s.items() if k not in ("type", "z_min", "z_max")}
        t.add_row(s["type"], f"{s['z_min']:.3f}", f"{s['z_max']:.3f}",
                  ", ".join(f"{k}={v:.4g}" for k, v in params.items()))
    return t


def store_info(url: str) -> Iterator[object]:
    """What a store holds, as printable lines and tables."""
    store = FurnaceStore.open(url)
    check_store(store)  # a store with arrays missing is an error, not a short account
    a = store.attrs
    job = a.get("job", {})
    yield f"[bold]furnace store[/bold] {url}"
    methods = ", ".join(job.get("methods", []))
    yield f"  job {job.get('name', '?')}, {len(job.get('scans', []))} scan file(s), methods {methods}"
    sw = a.get("software", {})
    yield "  software " + ", ".join(f"{k} {v}" for k, v in sw.items())
    stages = a.get("stages", {})
    yield "  stages complete: " + (", ".join(stages) if stages else "none")
    ing = stages.get("ingest")
    if ing:
        yield (f"  points: {ing['points']:,} in {ing['scans']} scan(s) "
               f"({ing['missing']:,} missing returns)")
    sec = stages.get("sections")
    if sec:
        yield f"  sections: {sec['section_points']:,} points on {sec['planes']} planes"
    if "axis" in a:
        p, d = a["axis"]["point"], a["axis"]["direction"]
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, d[2]))))
        yield (f"  axis: through ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, "
               f"direction ({d[0]:.5f}, {d[1]:.5f}, {d[2]:.5f}), tilt {tilt:.3f} deg")
    if "circles" in a:
        c = a["circles"]
        yield f"  circles: {c['fitted']} of {c['planes']} planes fitted, {c['dropped']} dropped"
    if a.get("segments"):
        yield _segments_table(a["segments"])
    for method in store.methods():
        levels = maps.map_levels(store, method)
        lv = levels[0]
        yield (f"  map {method}: {lv.n_z} x {lv.n_theta} px ({lv.n_z * lv.n_theta / 1e6:.1f} Mpx), "
               f"pixel {lv.pixel_z_m * 1000:.2f} mm, {len(levels)} levels; "
               f"xarray.open_zarr({url!r}, group='maps/{method}/0')")
        ql = posixpath.join(url, "quicklook", f"{method}.png")
        yield f"    quicklook {ql}"
    if "change" in a:  # a change store (furnace compare)
        c = a["change"]
        yield (f"  change {c.get('pair')}: {c.get('cells_significant', 0):,} of "
               f"{c.get('cells_observed', 0):,} cells significant; "
               f"xarray.open_zarr({url!r}, group='changes/{c.get('pair')}/0')")
    if "regions" in store.root:
        for name in sorted(store.root["regions"].group_keys()):
            g = store.root[f"regions/{name}"]
            if "matches" in g.attrs:  # a change store's regions across the pair
                counts = g.attrs.get("settings", {}).get("counts", {})
                yield (f"  regions {name}: {len(g.attrs['matches'])} rows ("
                       + ", ".join(f"{n} {k}" for k, n in counts.items() if n) + ")")
                continue
            regs = g.attrs.get("regions", [])
            yield f"  regions {name}: {len(regs)}"


def describe_results(url: str, truth_path: str | None = None) -> Iterator[object]:
    """The demo's closing account: what was found, how well, and where to look."""
    yield from store_info(url)
    if truth_path:
        from furnace_wall.pipeline.evaluate import evaluate_store

        scores = evaluate_store(url, truth_path)
        t = Table(title="against the simulator's truth", header_style="bold")
        for col in ("method", "patches found", "false alarm", "depth error", "verdict"):
            t.add_column(col)
        for method, s in scores["methods"].items():
            t.add_row(method, f"{s['found']} / {s['patches']}", f"{100 * s['false_alarm']:.2f} %",
                      f"{1000 * s['depth_error_m']:.1f} mm", s["verdict"])
        yield t
    store = FurnaceStore.open(url)
    if "regions" in store.root:
        for method in sorted(store.root["regions"].group_keys()):
            regs = store.root[f"regions/{method}"].attrs.get("regions", [])
            t = Table(title=f"largest deterioration regions ({method}, past 5 cm)", header_style="bold")
            for col in ("id", "kind", "around (deg)", "height (m)", "area (m2)", "max depth (cm)",
                        "volume (m3)"):
                t.add_column(col)
            for r in regs[:6]:
                t.add_row(str(r["id"]), r["kind"], f"{math.degrees(r['centroid_theta_rad']):.1f}",
                          f"{r['centroid_z_m']:.2f}", f"{r['area_m2']:.3f}",
                          f"{100 * r['max_depth_m']:.1f}", f"{r['volume_m3']:.4f}")
            yield t
    yield f"next: furnace info {url} | furnace regions {url} --method robust | furnace serve {url}"


def dumps(obj: object) -> str:
    return json.dumps(obj, indent=1, sort_keys=True)
