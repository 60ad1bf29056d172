"""What a plant dashboard does with a furnace store, with xarray, pandas and matplotlib only.

Opens a method's difference map at the level that fits the picture, plots it unrolled
(theta round the axis, z up it) with the regions past the repair depth boxed and numbered, and
lists the five deepest regions::

    python examples/dashboard.py STORE.zarr --method robust --out wall.png

Nothing here imports the service: the store is plain Zarr (consolidated metadata, OME-Zarr
multiscale maps, the regions as a table along ``region``), see docs/reading-the-store.md.
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")  # a file, no display

import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import xarray as xr  # noqa: E402

REPAIR_DEPTH_M = 0.05


def open_map(store: str, method: str, max_columns: int = 2000) -> xr.Dataset:
    """The finest pyramid level of ``maps/<method>`` at most ``max_columns`` wide."""
    tree = xr.open_datatree(store, engine="zarr")
    levels = sorted(tree["maps"][method].children, key=int)
    for level in levels:
        ds = tree["maps"][method][level].to_dataset()
        if ds.sizes["theta"] <= max_columns:
            return ds
    return ds


def deepest(regions: pd.DataFrame, n: int = 5) -> pd.DataFrame:
    cols = ["id", "kind", "max_depth_m", "mean_depth_m", "area_m2", "volume_m3",
            "centroid_theta_rad", "centroid_z_m"]
    return regions.nlargest(n, "max_depth_m")[cols].reset_index(drop=True)


def plot(ds: xr.Dataset, regions: pd.DataFrame, title: str) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(12, 6), layout="constrained")
    # wearing (away from the axis) red, scaffolding blue, healthy wall green
    ds["difference"].plot.imshow(ax=ax, x="theta", y="z", cmap="turbo", vmin=-0.1, vmax=0.1,
                                 cbar_kwargs={"label": "difference (m), + = wearing"})
    # the repair depth as a contour of the map itself
    ds["difference"].fillna(0).pipe(abs).plot.contour(ax=ax, x="theta", y="z",
                                                      levels=[REPAIR_DEPTH_M], colors="k",
                                                      linewidths=0.6)
    for r in regions.itertuples():
        # a box crossing theta = 0 starts near 2 pi and ends near 0: draw its two parts
        spans = ([(r.theta_min_rad, r.theta_max_rad)] if r.theta_min_rad <= r.theta_max_rad
                 else [(r.theta_min_rad, float(ds.theta.max())), (0.0, r.theta_max_rad)])
        for t0, t1 in spans:
            ax.add_patch(mpatches.Rectangle((t0, r.z_min_m), t1 - t0, r.z_max_m - r.z_min_m,
                                            fill=False, edgecolor="magenta", linewidth=1))
        ax.annotate(str(r.id), (r.centroid_theta_rad, r.z_max_m), color="magenta",
                    fontsize=8, ha="center", va="bottom")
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
    fig = plot(ds, regions, f"{args.method}: {len(regions)} regions past "
                            f"{100 * REPAIR_DEPTH_M:.0f} cm")
    fig.savefig(args.out, dpi=100)
    print(deepest(regions).to_string(index=False))


if __name__ == "__main__":
    main()
