"""Plots of tables: the depth of each region against the campaign's date (``furnace history
--plot``), as PNG bytes. matplotlib is optional (the ``plots`` extra): without it the plot is
one clear error, the tables still work."""

from __future__ import annotations

import datetime
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

from furnace_wall.storage.errors import StoreError

#: tracks drawn at most per kind (those seen by the most campaigns, then the deepest)
MAX_TRACKS = 15
KINDS = ("wearing", "scaffolding")


def history_png(rows: Sequence[Mapping[str, Any]], *, title: str = "region depth") -> bytes:
    """Largest depth (mm) of every track against date: one panel per kind, one line a track,
    its number at its last point.

    Raises
    ------
    StoreError
        When matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise StoreError("--plot needs matplotlib (pip install matplotlib, or "
                         "'furnace-wall[plots]')") from None
    series: dict[int, list[tuple[datetime.date, float]]] = {}
    kinds: dict[int, str] = {}
    for r in rows:
        d = r.get("max_depth_m")
        if d is None or not math.isfinite(float(d)):
            continue
        series.setdefault(int(r["track"]), []).append(
            (datetime.date.fromisoformat(str(r["date"])), 1000.0 * float(d)))
        kinds[int(r["track"])] = str(r["kind"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), dpi=100, sharex=True)
    try:
        for ax, kind in zip(axes, KINDS, strict=True):
            mine = [t for t in series if kinds[t] == kind]
            shown = sorted(mine, key=lambda t: (-len(series[t]), -max(v for _d, v in
                                                                      series[t])))[:MAX_TRACKS]
            for t in sorted(shown):
                pts = sorted(series[t])
                (line,) = ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=4)
                ax.annotate(str(t), pts[-1], textcoords="offset points", xytext=(5, 0),
                            fontsize=8, color=line.get_color(), va="center")
            more = len(mine) - len(shown)
            ax.set_title(f"{kind}: {len(shown)} tracks" + (f" ({more} more not drawn)"
                                                            if more > 0 else ""), fontsize=10)
            ax.set_xlabel("campaign date")
            ax.set_ylabel("largest depth (mm)")
            ax.grid(True, alpha=0.3)
        fig.suptitle(title)
        fig.autofmt_xdate()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    return buf.getvalue()
