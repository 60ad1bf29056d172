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

#: tracks drawn at most (the deepest at the last campaign that saw them)
MAX_TRACKS = 20
_KIND_STYLE = {"wearing": "-", "scaffolding": "--"}


def history_png(rows: Sequence[Mapping[str, Any]], *, title: str = "region depth") -> bytes:
    """Largest depth (mm) of every track against date, one line a track (wearing solid,
    scaffolding dashed), labelled with its number.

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
    shown = sorted(series, key=lambda t: -series[t][-1][1])[:MAX_TRACKS]
    fig, ax = plt.subplots(figsize=(8, 5), dpi=100)
    try:
        for t in sorted(shown):
            pts = sorted(series[t])
            ax.plot([p[0] for p in pts], [p[1] for p in pts], _KIND_STYLE.get(kinds[t], "-"),
                    marker="o", label=f"{t} {kinds[t]}")
        ax.set_xlabel("campaign date")
        ax.set_ylabel("largest depth (mm)")
        more = len(series) - len(shown)
        ax.set_title(title + (f" ({more} shallower tracks not drawn)" if more > 0 else ""))
        ax.grid(True, alpha=0.3)
        if shown:
            ax.legend(title="track", fontsize=8, ncol=2, loc="best")
        fig.autofmt_xdate()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    return buf.getvalue()
