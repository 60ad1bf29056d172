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
(docs/design.md, "Defaults"). ``FURNACE_<TABLE>__<KEY>`` environment variables override the file
(``FURNACE_RASTER__PIXEL_M=0.005``).

Each key carries its unit and meaning as field metadata, from which
``python -m furnace_wall.pipeline.config --reference`` writes ``docs/job-file.md``.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import posixpath
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from furnace_wall.storage.errors import JobError

KNOWN_METHODS = ("nominal", "strips", "bspline", "robust")


def _key(default: Any, unit: str, doc: str) -> Any:
    """A job-file key: its default, its unit ("" when it has none) and what it means."""
    return field(default=default, metadata={"unit": unit, "doc": doc})


@dataclass(frozen=True, slots=True)
class IngestParams:
    chunk_points: int = _key(2_000_000, "points", "Points per ingest task and per Zarr chunk of "
                             "`points/` (whole grid columns, so about this many).")


@dataclass(frozen=True, slots=True)
class SectionParams:
    interval_m: float = _key(0.05, "m", "Spacing of the horizontal slicing planes (paper: 5 cm).")
    jump_factor: float = _key(4.0, "", "A grid edge longer than this times the shorter neighbouring "
                              "edge on its grid line is a depth jump (an occluder's silhouette) "
                              "and is not sliced.")
    chunk_points: int = _key(1_000_000, "points", "Points per chunk of the `sections/` arrays.")


@dataclass(frozen=True, slots=True)
class CircleParams:
    band_m: float = _key(0.10, "m", "RANSAC inlier band of the circle fit per plane (paper: 10 cm).")
    iterations: int = _key(256, "", "Most RANSAC samples (3 points each) per plane.")
    min_inliers: int = _key(50, "points", "A plane's circle is kept with at least this many inliers.")
    min_inlier_fraction: float = _key(0.3, "", "... and with at least this fraction of the plane's "
                                      "section points as inliers.")


@dataclass(frozen=True, slots=True)
class AxisParams:
    band_m: float = _key(0.05, "m", "Inlier band of the centre line: a circle centre further "
                         "from the line than this does not vote for it.")


@dataclass(frozen=True, slots=True)
class SegmentParams:
    tolerance_m: float = _key(0.02, "m", "Deviation scale of the radius profile's segmentation: a "
                              "break must change the local fit by more than this (RMS).")
    min_length_m: float = _key(0.3, "m", "Shortest segment (cylinder, cone or torus) along the axis.")


@dataclass(frozen=True, slots=True)
class RasterParams:
    pixel_m: float | None = _key(None, "m", "Map pixel. Unset: from the point spacing on the wall "
                                 "(about one point a pixel), under 1 cm.")
    threshold_m: float = _key(0.3, "m", "Points further than this from the reference are not "
                              "mapped (platforms, inner structures).")
    chunk: int = _key(512, "pixels", "Side of a map chunk and of a tile block: 128, 256, 512, "
                      "1024 or 2048.")


@dataclass(frozen=True, slots=True)
class SurfaceParams:
    strips: int = _key(16, "", "`strips`: angular strips round the wall (paper: 16).")
    strip_weight: float = _key(100.0, "", "`strips`: weight of a strip's own points against 1 for "
                               "the others (paper eq. 2).")
    bspline_spans: int = _key(8, "", "`bspline`: knot spans each way per segmented region "
                              "(paper: 8 x 8).")
    bspline_lambda: float = _key(1e-4, "", "`bspline` and `robust`: weight of the "
                                 "second-difference penalty (paper eq. 4).")
    max_feature_m: float = _key(1.0, "m", "`robust`: the largest deterioration to find; sets the "
                                "correction's knot spacing.")


@dataclass(frozen=True, slots=True)
class RegionParams:
    min_depth_m: float = _key(0.05, "m", "Repair depth: regions are connected pixels deeper "
                              "than this.")
    min_area_m2: float = _key(0.01, "m2", "Regions smaller than this are dropped.")


@dataclass(frozen=True, slots=True)
class JobConfig:
    scans: tuple[str, ...] = field(metadata={
        "unit": "", "shown": "required",
        "doc": "Scan files in job order (PTX), relative to the job file, or URLs."})
    store: str = field(metadata={
        "unit": "", "shown": "`\"furnace.zarr\"`",
        "doc": "The furnace store to write, relative to the job file, or a URL."})
    name: str = field(default="furnace", metadata={
        "unit": "", "shown": "the store's name",
        "doc": "The furnace's name, kept with the job in the store (the store's file name "
        "without `.zarr` when not given)."})
    methods: tuple[str, ...] = _key(("nominal",), "", "Reference methods to map: any of "
                                    "`nominal`, `strips`, `bspline`, `robust`.")
    seed: int = _key(0, "", "Seed of every random choice (RANSAC samples): the same seed gives "
                     "the same maps on any number of workers.")
    date: str | None = _key(None, "", "The campaign's date (ISO `YYYY-MM-DD`, a TOML date or a "
                            "string): turns the change between two stores into a rate.")
    furnace: str | None = _key(None, "", "Which furnace this is, the same for every campaign of "
                               "it: `furnace history` refuses stores of different furnaces.")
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
        d.pop("furnace")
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
        except (TypeError, ValueError, OverflowError):
            raise JobError(f"{where}: {key} = {value!r} is not a number") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise JobError(f"{where}: {key} = {value!r} is not finite")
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
    unknown = set(data) - set(_TABLES) - {"job"}
    if unknown:
        raise JobError(f"{where}: unknown table(s) {sorted(unknown)}")
    for tname in ("job", *_TABLES):
        if not isinstance(data.get(tname, {}), dict):
            raise JobError(f"{where}: {tname} must be a table ([{tname}])")
    job = dict(data.get("job", {}))
    scans = job.pop("scans", None)
    if not scans or not isinstance(scans, list) or not all(isinstance(s, str) for s in scans):
        raise JobError(f"{where}: [job] scans must be a non-empty list of file paths")
    store = job.pop("store", None) or "furnace.zarr"
    if not isinstance(store, str):
        raise JobError(f"{where}: [job] store must be a path or URL (a string)")
    methods = job.pop("methods", ["nominal"])
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise JobError(f"{where}: [job] methods must be a list of names "
                       f"(known: {', '.join(KNOWN_METHODS)})")
    bad = [m for m in methods if m not in KNOWN_METHODS]
    if bad or not methods:
        raise JobError(f"{where}: unknown method(s) {bad} (known: {', '.join(KNOWN_METHODS)})")
    name = str(job.pop("name", Path(str(store)).stem))
    try:
        seed = job.pop("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int | str):
            raise TypeError
        seed = int(seed)
    except (TypeError, ValueError, OverflowError):
        raise JobError(f"{where}: [job] seed must be an integer") from None
    date = _job_date(job.pop("date", None), where)
    furnace = job.pop("furnace", None)
    if furnace is not None and (not isinstance(furnace, str) or not furnace.strip()):
        raise JobError(f"{where}: [job] furnace must be a non-empty string")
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
        furnace=furnace,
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
    except IsADirectoryError:
        raise JobError(f"{path}: is a folder, not a {what}") from None
    except PermissionError:
        raise JobError(f"{path}: no permission to read the {what}") from None
    except UnicodeDecodeError as exc:
        raise JobError(f"{path}: not UTF-8 text ({exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise JobError(f"{path}: not valid TOML: {exc}") from None
    except ValueError as exc:  # a path with a NUL byte
        raise JobError(f"{path!r}: cannot be opened: {exc}") from None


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


def _default_text(f: dataclasses.Field) -> str:
    if "shown" in f.metadata:  # a default that build_config derives, not the field's own
        return f.metadata["shown"]
    if f.default is None:
        return "unset"
    return f"`{_toml_value(f.default)}`"


def _row(f: dataclasses.Field, env: str | None = None) -> str:
    cells = [f"`{f.name}`", _default_text(f), f.metadata.get("unit") or "-", f.metadata["doc"]]
    if env is not None:
        cells.append(env)
    return "| " + " | ".join(cells) + " |"


def reference_markdown() -> str:
    """``docs/job-file.md``: every job-file key with its default, unit, meaning and override."""
    head = "| key | default | unit | meaning | environment override |"
    sep = "|---|---|---|---|---|"
    lines = [
        "# Job file reference",
        "",
        "<!-- written by `python -m furnace_wall.pipeline.config --reference`; edit the field "
        "metadata in pipeline/config.py, not this file -->",
        "",
        "A job file is TOML: a `[job]` table (the scans, the store, the methods) and optional "
        "tables of parameters. Every key but `scans` is optional; the defaults are the paper's "
        "values. Relative paths are taken from the job file's folder. `furnace simulate` writes "
        "one beside the scans it makes; `furnace run SCAN.ptx ... --out STORE` builds one from "
        "its arguments.",
        "",
        "```toml",
        "[job]",
        'scans = ["scans/scan-00.ptx", "scans/scan-01.ptx"]',
        'store = "furnace-7.zarr"',
        'methods = ["nominal", "robust"]',
        "",
        "[raster]",
        "pixel_m = 0.005",
        "```",
        "",
        "## Environment overrides",
        "",
        "A variable `FURNACE_<TABLE>__<KEY>` (table and key upper-cased, two underscores between "
        "them) overrides that key of the file, or of the defaults, for every command that reads "
        "a job: `FURNACE_RASTER__PIXEL_M=0.005 furnace run job.toml`. The value is read as a "
        "number of the key's type; an unknown key in a known table is an error (exit 2), "
        "variables of other tables are ignored. The `[job]` table has no overrides: use the "
        "command's options (`--out`, `--methods`).",
        "",
        "Changing any key but `store` and `name` changes the job's fingerprint: a rerun into "
        "an existing store is refused unless `--force`.",
        "",
        "## `[job]`",
        "",
        head.replace(" environment override |", ""),
        sep[:-4],
    ]
    lines += [_row(f) for f in dataclasses.fields(JobConfig) if f.name not in _TABLES]
    for tname, cls in _TABLES.items():
        lines += ["", f"## `[{tname}]`", "", head, sep]
        lines += [_row(f, f"`FURNACE_{tname.upper()}__{f.name.upper()}`")
                  for f in dataclasses.fields(cls)]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if sys.argv[1:] != ["--reference"]:
        sys.exit("usage: python -m furnace_wall.pipeline.config --reference > docs/job-file.md")
    sys.stdout.write(reference_markdown())
