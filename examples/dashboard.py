"""What a plant dashboard does with a furnace store, with xarray, pandas and matplotlib only.

Opens a method's difference map at the level that fits the picture, plots it unrolled
(theta round the axis, z up it) with the outlines of the regions past the repair depth (from
the label image of their ids) and their numbers, and lists the five deepest regions::

    python examples/dashboard.py STORE.zarr --method robust --out wall.png

Nothing here imports the service: the store is plain Zarr (consolidated metadata, OME-Zarr
multiscale maps, the regions as a table along ``region``), see docs/reading-the-store.md.
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")  # a file, no display

import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import xarray as xr  # noqa: E402

REPAIR_DEPTH_M = 0.05


def open_map(store: str, method: str, max_columns: int = 2000) -> xr.Dataset:
    """The finest pyramid level of ``maps/<method>`` at most ``max_columns`` wide."""
    tree = xr.open_datatree(store, engine="zarr")
    # the levels are the groups named by numbers (beside them "labels", the regions' ids)
    levels = sorted((k for k in tree["maps"][method].children if k.isdigit()), key=int)
    for level in levels:
        ds = tree["maps"][method][level].to_dataset()
        if ds.sizes["theta"] <= max_columns:
            return ds
    return ds


def deepest(regions: pd.DataFrame, n: int = 5) -> pd.DataFrame:
    cols = ["id", "kind", "max_depth_m", "mean_depth_m", "area_m2", "volume_m3",
            "centroid_theta_rad", "centroid_z_m"]
    return regions.nlargest(n, "max_depth_m")[cols].reset_index(drop=True)


def plot(ds: xr.Dataset, ids: xr.DataArray, regions: pd.DataFrame, title: str) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(12, 6), layout="constrained")
    # wearing (away from the axis) red, scaffolding blue, healthy wall green
    ds["difference"].plot.imshow(ax=ax, x="theta", y="z", cmap="turbo", vmin=-0.1, vmax=0.1,
                                 cbar_kwargs={"label": "difference (m), + = wearing"})
    # each region's outline: the edge of its ids in the label image, at about the map's level
    step = max(1, ids.sizes["theta"] // ds.sizes["theta"])
    sub = ids[::step, ::step]
    ax.contour(sub["theta"], sub["z"], sub.values > 0, levels=[0.5], colors="magenta",
               linewidths=0.8)
    for r in regions.itertuples():
        ax.annotate(str(r.id), (r.centroid_theta_rad, r.centroid_z_m), color="magenta",
                    fontsize=8, ha="center", va="center")
    ax.set_xlabel("theta (rad)")
    ax.set_ylabel("z (m along the axis)")
    ax.set_title(title)
    return fig


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("store")
    p.add_argument("--method", default="nominal")
    p.add_argument("--out", default="wall.png")
    args = p.parse_args(argv)

    ds = open_map(args.store, args.method)
    regions = xr.open_zarr(args.store, group=f"regions/{args.method}").to_dataframe()
    # the label image has no coordinates of its own: level 0's are the map's level 0
    level0 = xr.open_zarr(args.store, group=f"maps/{args.method}/0")
    ids = xr.open_zarr(args.store, group=f"maps/{args.method}/labels/regions/0")["region_id"]
    ids = ids.assign_coords(z=level0["z"], theta=level0["theta"])
    fig = plot(ds, ids, regions, f"{args.method}: {len(regions)} regions past "
                                 f"{100 * REPAIR_DEPTH_M:.0f} cm")
    fig.savefig(args.out, dpi=100)
    print(deepest(regions).to_string(index=False))


if __name__ == "__main__":
    main()
