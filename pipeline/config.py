"""The job configuration: scans, store and every parameter, from a TOML job file and options.

A job file (``job.toml``) looks like::

    [job]
    name = "furnace-7"
    scans = ["scans/scan-00.ptx", "scans/scan-01.ptx"]   # relative to the job file, or URLs
    store = "furnace-7.zarr"
    methods = ["nominal"]
    seed = 0

    [sections]
    interval_m = 0.05

Every table and key is optional except ``scans``; omitted values take the paper's defaults
(DESIGN.md section 5). ``FURNACE_<TABLE>__<KEY>`` environment variables override the file
(``FURNACE_RASTER__PIXEL_M=0.005``).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import posixpath
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from furnace_wall.storage.errors import JobError

KNOWN_METHODS = ("nominal", "strips", "bspline", "robust")


@dataclass(frozen=True, slots=True)
class IngestParams:
    chunk_points: int = 2_000_000  # points per ingest task and per Zarr chunk of points/


@dataclass(frozen=True, slots=True)
class SectionParams:
    interval_m: float = 0.05
    jump_factor: float = 4.0
    chunk_points: int = 1_000_000  # points per chunk of sections/ arrays


@dataclass(frozen=True, slots=True)
class CircleParams:
    band_m: float = 0.10
    iterations: int = 256
    min_inliers: int = 50
    min_inlier_fraction: float = 0.3


@dataclass(frozen=True, slots=True)
class AxisParams:
    band_m: float = 0.05


@dataclass(frozen=True, slots=True)
class SegmentParams:
    tolerance_m: float = 0.02
    min_length_m: float = 0.3


@dataclass(frozen=True, slots=True)
class RasterParams:
    pixel_m: float | None = None  # None: from the point spacing on the wall, under 1 cm
    threshold_m: float = 0.3
    chunk: int = 512


@dataclass(frozen=True, slots=True)
class SurfaceParams:
    strips: int = 16               # strips: angular strips (paper: 16)
    strip_weight: float = 100.0    # strips: weight of a strip's own points (paper eq. 2)
    bspline_spans: int = 8         # bspline: knot spans each way per region (paper: 8 x 8)
    bspline_lambda: float = 1e-4   # bspline / robust: the eq. 4 penalty weight
    max_feature_m: float = 1.0     # robust: largest deterioration to find, metres


@dataclass(frozen=True, slots=True)
class RegionParams:
    min_depth_m: float = 0.05
    min_area_m2: float = 0.01


@dataclass(frozen=True, slots=True)
class JobConfig:
    scans: tuple[str, ...]
    store: str
    name: str = "furnace"
    methods: tuple[str, ...] = ("nominal",)
    seed: int = 0
    #: the campaign's date (ISO ``YYYY-MM-DD``), which turns change between stores into a rate
    date: str | None = None
    ingest: IngestParams = field(default_factory=IngestParams)
    sections: SectionParams = field(default_factory=SectionParams)
    circles: CircleParams = field(default_factory=CircleParams)
    axis: AxisParams = field(default_factory=AxisParams)
    segments: SegmentParams = field(default_factory=SegmentParams)
    raster: RasterParams = field(default_factory=RasterParams)
    surfaces: SurfaceParams = field(default_factory=SurfaceParams)
    regions: RegionParams = field(default_factory=RegionParams)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def parameters(self) -> dict[str, Any]:
        """Everything that changes the result (not where the store lives)."""
        d = self.to_dict()
        d.pop("store")
        d.pop("name")
        d.pop("date")  # when it was scanned does not change the map
        return d

    def replace(self, **changes: Any) -> JobConfig:
        return dataclasses.replace(self, **changes)


_TABLES = {
    "ingest": IngestParams, "sections": SectionParams, "circles": CircleParams,
    "axis": AxisParams, "segments": SegmentParams, "raster": RasterParams,
    "surfaces": SurfaceParams, "regions": RegionParams,
}


def _is_url(path: str) -> bool:
    return "://" in path


def _resolve(base: str, path: str) -> str:
    if _is_url(path) or os.path.isabs(path):
        return path
    if _is_url(base):
        return posixpath.join(base, path)
    return str(Path(base) / path)


def _coerce(where: str, cls: type, table: dict[str, Any]) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key not in fields:
            raise JobError(f"{where}: unknown key {key!r} (known: {', '.join(fields)})")
        default = fields[key].default
        try:
            if isinstance(default, bool):
                value = bool(value)
            elif isinstance(default, int) and not isinstance(default, bool):
                if isinstance(value, float) and not value.is_integer():
                    raise ValueError
                value = int(value)
            elif isinstance(default, float) or (default is None and value is not None):
                value = float(value)
        except (TypeError, ValueError):
            raise JobError(f"{where}: {key} = {value!r} is not a number") from None
        kwargs[key] = value
    return cls(**kwargs)


def _env_overrides(env: dict[str, str]) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for name, value in env.items():
        if not name.startswith("FURNACE_") or "__" not in name:
            continue
        table, _, key = name[len("FURNACE_"):].lower().partition("__")
        if table in _TABLES:
            out.setdefault(table, {})[key] = value
    return out


def build_config(
    data: dict[str, Any],
    *,
    where: str,
    base_dir: str = ".",
    env: dict[str, str] | None = None,
) -> JobConfig:
    """A JobConfig from parsed TOML ``data``; ``where`` names the source in error messages."""
    job = dict(data.get("job", {}))
    unknown = set(data) - set(_TABLES) - {"job"}
    if unknown:
        raise JobError(f"{where}: unknown table(s) {sorted(unknown)}")
    scans = job.pop("scans", None)
    if not scans or not isinstance(scans, list) or not all(isinstance(s, str) for s in scans):
        raise JobError(f"{where}: [job] scans must be a non-empty list of file paths")
    store = job.pop("store", None) or "furnace.zarr"
    methods = job.pop("methods", ["nominal"])
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in KNOWN_METHODS]
    if bad or not methods:
        raise JobError(f"{where}: unknown method(s) {bad} (known: {', '.join(KNOWN_METHODS)})")
    name = str(job.pop("name", Path(str(store)).stem))
    try:
        seed = int(job.pop("seed", 0))
    except (TypeError, ValueError):
        raise JobError(f"{where}: [job] seed must be an integer") from None
    date = _job_date(job.pop("date", None), where)
    if job:
        raise JobError(f"{where}: unknown key(s) in [job]: {sorted(job)}")
    tables: dict[str, Any] = {}
    overrides = _env_overrides(dict(os.environ if env is None else env))
    for tname, cls in _TABLES.items():
        table = dict(data.get(tname, {}))
        table.update(overrides.get(tname, {}))
        tables[tname] = _coerce(f"{where}: [{tname}]", cls, table)
    cfg = JobConfig(
        scans=tuple(_resolve(base_dir, s) for s in scans),
        store=_resolve(base_dir, str(store)),
        name=name,
        methods=tuple(dict.fromkeys(methods)),
        seed=seed,
        date=date,
        **tables,
    )
    validate(cfg, where)
    return cfg


def _job_date(value: Any, where: str) -> str | None:
    """``[job] date`` as an ISO date string: a TOML date (``2026-05-01``) or such a string."""
    if value is None:
        return None
    if isinstance(value, datetime.datetime):
        value = value.date()
    if isinstance(value, datetime.date):
        return value.isoformat()
    try:
        return datetime.date.fromisoformat(str(value)).isoformat()
    except ValueError:
        raise JobError(f"{where}: [job] date = {value!r} is not a date (YYYY-MM-DD)") from None


def validate(cfg: JobConfig, where: str) -> None:
    checks = [
        (cfg.sections.interval_m > 0, "sections.interval_m must be > 0"),
        (cfg.sections.jump_factor > 1, "sections.jump_factor must be > 1"),
        (cfg.circles.band_m > 0, "circles.band_m must be > 0"),
        (cfg.ingest.chunk_points >= 1000, "ingest.chunk_points must be >= 1000"),
        (cfg.raster.pixel_m is None or 0 < cfg.raster.pixel_m < 0.5,
         "raster.pixel_m must be in (0, 0.5) metres"),
        (cfg.raster.threshold_m > 0, "raster.threshold_m must be > 0"),
        (cfg.raster.chunk in (128, 256, 512, 1024, 2048), "raster.chunk must be 128..2048"),
        (cfg.surfaces.strips >= 3, "surfaces.strips must be >= 3"),
        (cfg.surfaces.bspline_spans >= 2, "surfaces.bspline_spans must be >= 2"),
        (cfg.surfaces.max_feature_m > 0, "surfaces.max_feature_m must be > 0"),
        (cfg.regions.min_depth_m > 0, "regions.min_depth_m must be > 0"),
    ]
    for ok, message in checks:
        if not ok:
            raise JobError(f"{where}: {message}")


def read_toml(path: str, what: str) -> dict[str, Any]:
    """A TOML file's contents; a missing or malformed file is a JobError naming it."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise JobError(f"{path}: no such {what}") from None
    except tomllib.TOMLDecodeError as exc:
        raise JobError(f"{path}: not valid TOML: {exc}") from None


def load_job(path: str, *, env: dict[str, str] | None = None) -> JobConfig:
    """Read a job file (TOML)."""
    data = read_toml(path, "job file")
    return build_config(data, where=str(path), base_dir=str(Path(path).parent), env=env)


def config_from_scans(scans: list[str], store: str, *, methods: list[str] | None = None,
                      env: dict[str, str] | None = None) -> JobConfig:
    data: dict[str, Any] = {"job": {"scans": list(scans), "store": store}}
    if methods:
        data["job"]["methods"] = methods
    return build_config(data, where="command line", env=env)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, datetime.date):  # a TOML local date, unquoted
        return v.isoformat()
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def job_toml(job: dict[str, Any], tables: dict[str, dict[str, Any]] | None = None) -> str:
    """TOML text of a job file (for ``furnace simulate``)."""
    lines = ["[job]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in job.items() if v is not None]
    for name, table in (tables or {}).items():
        lines += ["", f"[{name}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None]
    return "\n".join(lines) + "\n"
