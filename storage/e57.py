"""E57 files (ASTM E2807): the scans' metadata, their point records in bounded blocks, a writer.

An E57 file holds ``data3D``, a list of scans, each with an optional pose (a rotation quaternion
and a translation: world = R . local + t), optional ``indexBounds``, ``intensityLimits`` and
``colorLimits``, and ``points``, a compressed vector of records. A record has cartesian
(``cartesianX/Y/Z``) or spherical (``sphericalRange/Azimuth/Elevation``) coordinates in the
scan's local (scanner) frame, optionally ``cartesianInvalidState`` / ``sphericalInvalidState``
(non-zero: no return), ``intensity``, ``colorRed/Green/Blue`` and, in a structured scan,
``rowIndex`` / ``columnIndex``.

:func:`read_e57_scans` reads the metadata (the XML section), :func:`read_blocks` the records
of one scan through libE57's compressed-vector reader with buffers of a fixed number of
records (memory does not grow with the scan). libE57 cannot seek inside a compressed vector
(``CompressedVectorReader.seek`` raises "not implemented" in pye57 0.4's libE57Format), so a
scan is read front to back by one reader. :func:`write_e57` writes scans (the simulator's)
structured or not, in blocks, into a temporary file renamed into place.

libE57 reads local files only: a URL is refused (:func:`local_e57_path`) with a message that
says to copy the file to a local or shared folder. Bad input raises
:class:`~furnace_wall.storage.errors.E57FormatError` naming the file (and the scan, counted
from 1) and what is wrong, libE57's own reason quoted.
"""

from __future__ import annotations

import contextlib
import math
import os
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import fsspec
import numpy as np

from furnace_wall.storage.errors import E57FormatError

try:  # a core dependency; the guard names it where an install left it out
    from pye57 import libe57
except ImportError:  # pragma: no cover - the package is installed with the project
    libe57 = None

__all__ = [
    "E57_SIGNATURE",
    "E57Scan",
    "E57Write",
    "is_e57",
    "local_e57_path",
    "read_blocks",
    "read_e57_scans",
    "write_e57",
]

#: the first 8 bytes of every E57 file
E57_SIGNATURE = b"ASTM-E57"
#: records a block holds when read (about 40 MB of buffers with every field)
BLOCK_RECORDS = 1 << 20
CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
COLOURS = ("colorRed", "colorGreen", "colorBlue")
INDICES = ("columnIndex", "rowIndex")


def is_e57(path: str) -> bool:
    """Whether the file starts with the E57 signature (``ASTM-E57``); False for a file that
    cannot be opened (the reader of its other format says why)."""
    try:
        with fsspec.open(path, "rb") as f:
            return f.read(len(E57_SIGNATURE)) == E57_SIGNATURE
    except (OSError, ValueError):
        return False


def local_e57_path(path: str) -> str:
    """The local path of an E57 file (``file://`` stripped).

    Raises
    ------
    E57FormatError
        A URL of another protocol: libE57 reads local files only.
    """
    protocol, _, rest = str(path).partition("://")
    if not rest:
        return str(path)
    if protocol == "file":
        return rest
    raise E57FormatError(path, "E57 files are read from local paths only (libE57 cannot read "
                         f"{protocol}:// URLs); copy the file to a local or shared folder "
                         "that every worker sees and give that path")


@dataclass(frozen=True, slots=True)
class E57Scan:
    """One ``data3D`` scan of an E57 file: what is needed to read its records and place them."""

    path: str
    index: int  #: 0-based in ``data3D``
    name: str
    records: int
    spherical: bool
    fields: tuple[str, ...]  #: every field of its records
    has_pose: bool
    rotation: tuple[float, float, float, float]  #: quaternion (w, x, y, z)
    translation: tuple[float, float, float]  #: metres
    intensity_limits: tuple[float, float] | None  #: None: no intensity field
    colour_limits: tuple[tuple[float, float], ...] | None  #: None: no colour
    #: structured scans: (column minimum, column maximum, row minimum, row maximum)
    index_bounds: tuple[int, int, int, int] | None

    @property
    def structured(self) -> bool:
        return self.index_bounds is not None

    @property
    def coordinate_fields(self) -> tuple[str, str, str]:
        return SPHERICAL if self.spherical else CARTESIAN

    @property
    def invalid_field(self) -> str | None:
        name = "sphericalInvalidState" if self.spherical else "cartesianInvalidState"
        return name if name in self.fields else None

    @property
    def has_rgb(self) -> bool:
        return self.colour_limits is not None

    @property
    def label(self) -> str:
        """How messages name the scan: "scan 2 ('North')", counted from 1."""
        return f"scan {self.index + 1}" + (f" ({self.name!r})" if self.name else "")


def _require() -> None:
    if libe57 is None:  # pragma: no cover - see the import
        raise E57FormatError("pye57", "reading E57 needs the pye57 package: "
                             "pip install pye57 (it is a dependency of furnace-wall)")


def _reason(exc: Exception) -> str:
    """libE57's reason in one line (its messages carry lines of debug context)."""
    text = str(exc).strip().splitlines()
    return text[0].strip() if text else type(exc).__name__


def _value(node: object) -> float:
    """The number of an E57 Float, Integer or ScaledInteger node."""
    kind = type(node).__name__
    if kind == "ScaledIntegerNode":
        return float(node.scaledValue())  # type: ignore[attr-defined]
    return float(node.value())  # type: ignore[attr-defined]


def _child(node: object, name: str) -> object | None:
    return node[name] if node.isDefined(name) else None  # type: ignore[attr-defined]


def _limits(scan_node: object, proto: object, field: str, box: str,
            lo_name: str, hi_name: str) -> tuple[float, float]:
    """A field's limits from the scan's ``box`` (``intensityLimits``...), else from the
    prototype's declared bounds, else the unit range."""
    limits = _child(scan_node, box)
    if limits is not None:
        lo, hi = _child(limits, lo_name), _child(limits, hi_name)
        if lo is not None and hi is not None and _value(hi) > _value(lo):
            return _value(lo), _value(hi)
    from pye57.utils import get_node

    node = get_node(proto, field)
    kind = type(node).__name__
    if kind == "IntegerNode":
        lo, hi = float(node.minimum()), float(node.maximum())
    elif kind == "ScaledIntegerNode":
        lo, hi = float(node.scaledMinimum()), float(node.scaledMaximum())
    else:
        lo, hi = float(node.minimum()), float(node.maximum())
    if math.isfinite(lo) and math.isfinite(hi) and hi > lo and hi - lo < 1e30:
        return lo, hi
    return 0.0, 1.0


def read_e57_scans(path: str) -> list[E57Scan]:
    """The scans of an E57 file, in ``data3D`` order.

    Reads the file's metadata; for a structured scan without ``indexBounds``, also one pass
    over its row and column indices.

    Raises
    ------
    E57FormatError
        A file libE57 refuses (bad checksum, signature, XML...), no scans, a scan with no
        points or without cartesian or spherical coordinates, or only one of rowIndex and
        columnIndex; a URL (:func:`local_e57_path`).
    """
    _require()
    local = local_e57_path(path)
    try:
        imf = libe57.ImageFile(local, "r")
    except Exception as exc:  # noqa: BLE001 - libE57 raises one type for every reason
        raise E57FormatError(path, f"not a readable E57 file: {_reason(exc)}") from None
    try:
        root = imf.root()
        if not root.isDefined("data3D") or root["data3D"].childCount() == 0:
            raise E57FormatError(path, "holds no scans (its data3D list is empty)")
        d3 = root["data3D"]
        return [_scan(path, local, imf, d3[i], i) for i in range(d3.childCount())]
    except E57FormatError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise E57FormatError(path, f"its metadata cannot be read: {_reason(exc)}") from None
    finally:
        imf.close()


def _scan(path: str, local: str, imf: object, node: object, index: int) -> E57Scan:
    name_node = _child(node, "name")
    name = str(name_node.value()) if name_node is not None else ""  # type: ignore[attr-defined]
    label = f"scan {index + 1}" + (f" ({name!r})" if name else "")
    pts = node["points"]  # type: ignore[index]
    proto = libe57.StructureNode(pts.prototype())
    fields = tuple(proto.get(j).elementName() for j in range(proto.childCount()))
    records = int(pts.childCount())
    if records == 0:
        raise E57FormatError(path, f"{label} has no points")
    if all(f in fields for f in CARTESIAN):
        spherical = False
    elif all(f in fields for f in SPHERICAL):
        spherical = True
    else:
        raise E57FormatError(path, f"{label} has neither cartesian nor spherical coordinates "
                             f"(its fields: {', '.join(fields)})")
    rotation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
    translation: tuple[float, ...] = (0.0, 0.0, 0.0)
    pose = _child(node, "pose")
    if pose is not None:
        rot, tr = _child(pose, "rotation"), _child(pose, "translation")
        if rot is not None:
            rotation = tuple(_value(rot[k]) for k in "wxyz")  # type: ignore[index]
        if tr is not None:
            translation = tuple(_value(tr[k]) for k in "xyz")  # type: ignore[index]
        if not all(math.isfinite(v) for v in rotation + translation) or \
                sum(v * v for v in rotation) == 0:
            raise E57FormatError(path, f"{label} has a pose that is not finite or not a rotation")
    intensity = None
    if "intensity" in fields:
        intensity = _limits(node, proto, "intensity", "intensityLimits",
                            "intensityMinimum", "intensityMaximum")
    colours = None
    if all(c in fields for c in COLOURS):
        colours = tuple(_limits(node, proto, c, "colorLimits", f"{c}Minimum", f"{c}Maximum")
                        for c in COLOURS)
    has_index = [f in fields for f in INDICES]
    bounds = None
    if any(has_index):
        if not all(has_index):
            raise E57FormatError(path, f"{label} has only one of rowIndex and columnIndex")
        bounds = _index_bounds(path, local, imf, node, label, records)
    return E57Scan(path, index, name, records, spherical, fields, pose is not None,
                   rotation, translation, intensity, colours, bounds)  # type: ignore[arg-type]


def _index_bounds(path: str, local: str, imf: object, node: object, label: str,
                  records: int) -> tuple[int, int, int, int]:
    """(column min, column max, row min, row max) from ``indexBounds``, else from the records."""
    ib = _child(node, "indexBounds")
    names = ("columnMinimum", "columnMaximum", "rowMinimum", "rowMaximum")
    if ib is not None and all(_child(ib, n) is not None for n in names):
        b = tuple(int(_value(ib[n])) for n in names)  # type: ignore[index]
    else:
        lo = [np.iinfo(np.int64).max] * 2
        hi = [np.iinfo(np.int64).min] * 2
        for block in _blocks(path, imf, node, label, INDICES, BLOCK_RECORDS):
            for j, f in enumerate(INDICES):
                lo[j] = min(lo[j], int(block[f].min()))
                hi[j] = max(hi[j], int(block[f].max()))
        b = (lo[0], hi[0], lo[1], hi[1])
    if b[0] < 0 or b[2] < 0 or b[1] < b[0] or b[3] < b[2]:
        raise E57FormatError(path, f"{label} has index bounds {b} that hold no grid")
    return b  # type: ignore[return-value]


_DTYPES = {
    **{f: np.float64 for f in CARTESIAN + SPHERICAL + ("intensity",) + COLOURS},
    "rowIndex": np.longlong, "columnIndex": np.longlong,
    "cartesianInvalidState": np.int8, "sphericalInvalidState": np.int8,
}


def read_blocks(scan: E57Scan, fields: Sequence[str],
                block_records: int = BLOCK_RECORDS) -> Iterator[dict[str, np.ndarray]]:
    """The scan's records, ``block_records`` at a time, as one array a field (coordinates,
    intensity and colours float64, scaled integers already scaled; indices ``np.longlong``,
    since pye57 takes a numpy int64 buffer of format "l" as 32-bit integers; invalid states
    int8). The arrays are reused: a block is valid until the next is read.

    Raises
    ------
    E57FormatError
        A compressed vector libE57 cannot decode (its reason quoted), or a field the scan
        does not have.
    """
    _require()
    missing = [f for f in fields if f not in scan.fields]
    if missing:
        raise E57FormatError(scan.path, f"{scan.label} has no field {', '.join(missing)}")
    local = local_e57_path(scan.path)
    try:
        imf = libe57.ImageFile(local, "r")
    except Exception as exc:  # noqa: BLE001
        raise E57FormatError(scan.path, f"not a readable E57 file: {_reason(exc)}") from None
    try:
        node = imf.root()["data3D"][scan.index]
        yield from _blocks(scan.path, imf, node, scan.label, tuple(fields), block_records)
    finally:
        imf.close()


def _blocks(path: str, imf: object, node: object, label: str, fields: tuple[str, ...],
            block_records: int) -> Iterator[dict[str, np.ndarray]]:
    arrays = {f: np.empty(block_records, dtype=_DTYPES[f]) for f in fields}
    reader = None
    try:
        bufs = libe57.VectorSourceDestBuffer()
        for f, a in arrays.items():
            bufs.append(libe57.SourceDestBuffer(imf, f, a, block_records, True, True))
        reader = node["points"].reader(bufs)  # type: ignore[index]
        while True:
            n = int(reader.read())
            if n == 0:
                break
            yield {f: a[:n] for f, a in arrays.items()}
    except E57FormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - libE57's reason, whatever the type
        if isinstance(exc, GeneratorExit):  # pragma: no cover - a reader closed early
            raise
        raise E57FormatError(path, f"{label}: its points cannot be read: {_reason(exc)}") \
            from None
    finally:
        if reader is not None:
            with contextlib.suppress(Exception):
                reader.close()


# --------------------------------------------------------------------------- write


@dataclass(frozen=True, slots=True, eq=False)
class E57Write:
    """One scan to write, in its scanner frame (what :func:`write_e57` takes)."""

    xyz: np.ndarray  #: (columns, rows, 3) float metres, scanner frame; NaN = missing return
    intensity: np.ndarray  #: (columns, rows) float in 0..1
    rotation: tuple[float, float, float, float]  #: pose quaternion (w, x, y, z)
    translation: tuple[float, float, float]  #: pose translation, metres
    name: str = ""
    rgb: np.ndarray | None = None  #: (columns, rows, 3) uint8


def write_e57(path: str, scans: Sequence[E57Write], *, structured: bool = True,
              spherical: bool = False, decimals: int | None = 6,
              block_records: int = BLOCK_RECORDS, shuffle_seed: int | None = None) -> None:
    """Write scans to one E57 file, atomically (a temporary file renamed into place).

    Parameters
    ----------
    path : str
        Local path.
    scans : sequence of E57Write
    structured : bool
        Every grid cell a record, column after column, with ``rowIndex``/``columnIndex`` and
        the invalid state set for missing returns (as a scanner's own export); else only the
        valid points, with no indices (as software writes a scan after registration).
    spherical : bool
        Range, azimuth, elevation instead of cartesian coordinates.
    decimals : int or None
        Round cartesian coordinates to this many decimals (the same numbers a PTX file of
        ``decimals`` holds); None keeps them as they are.
    block_records : int
        Records written at a time.
    shuffle_seed : int or None
        Write the records in a random order drawn from this seed (files whose records do not
        come column after column, for the readers' tests); None: column after column.

    Raises
    ------
    ValueError
        No scan, or arrays of the wrong shape.
    """
    _require()
    if not scans:
        raise ValueError("write_e57 needs at least one scan")
    path = local_e57_path(str(path))
    parent, name = os.path.split(path)
    tmp = os.path.join(parent, f".{name}.{uuid.uuid4().hex[:12]}.tmp")
    try:
        imf = libe57.ImageFile(tmp, "w")
        try:
            _write_header(imf)
            for k, scan in enumerate(scans):
                _write_scan(imf, scan, k, structured, spherical, decimals, block_records,
                            shuffle_seed)
        finally:
            imf.close()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def _write_header(imf: object) -> None:
    root = imf.root()  # type: ignore[attr-defined]
    imf.extensionsAdd("", libe57.E57_V1_0_URI)  # type: ignore[attr-defined]
    root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
    root.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid5(uuid.NAMESPACE_URL, 'furnace')}}}"))
    root.set("versionMajor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MAJOR))
    root.set("versionMinor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MINOR))
    root.set("coordinateMetadata", libe57.StringNode(imf, ""))
    root.set("data3D", libe57.VectorNode(imf, True))
    root.set("images2D", libe57.VectorNode(imf, True))


def _struct(imf: object, values: dict[str, object]) -> object:
    node = libe57.StructureNode(imf)
    for key, v in values.items():
        if isinstance(v, int):
            node.set(key, libe57.IntegerNode(imf, v))
        else:
            node.set(key, libe57.FloatNode(imf, float(v)))  # type: ignore[arg-type]
    return node


def _write_scan(imf: object, scan: E57Write, k: int, structured: bool, spherical: bool,
                decimals: int | None, block_records: int, shuffle_seed: int | None) -> None:
    xyz = np.asarray(scan.xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"scan {k + 1}: xyz must be (columns, rows, 3), not {xyz.shape}")
    cols, rows = xyz.shape[:2]
    inten = np.asarray(scan.intensity, dtype=np.float64)
    if inten.shape != (cols, rows):
        raise ValueError(f"scan {k + 1}: intensity must be {(cols, rows)}, not {inten.shape}")
    if decimals is not None:
        xyz = np.round(xyz, decimals)
    flat = xyz.reshape(-1, 3)
    valid = np.all(np.isfinite(flat), axis=1) & np.any(flat != 0, axis=1)
    ci, ri = np.divmod(np.arange(cols * rows, dtype=np.int64), rows)
    sel = slice(None) if structured else valid
    data: dict[str, np.ndarray] = {}
    pts = np.where(valid[:, None], flat, 0.0)[sel]
    if spherical:
        rng = np.sqrt((pts ** 2).sum(axis=1))
        data["sphericalRange"] = rng
        data["sphericalAzimuth"] = np.arctan2(pts[:, 1], pts[:, 0])
        data["sphericalElevation"] = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    else:
        for j, f in enumerate(CARTESIAN):
            data[f] = pts[:, j]
    data["intensity"] = np.clip(np.where(valid, inten.reshape(-1), 0.0)[sel], 0.0, 1.0)
    rgb = None if scan.rgb is None else np.asarray(scan.rgb, dtype=np.uint8).reshape(-1, 3)
    if rgb is not None:
        for j, f in enumerate(COLOURS):
            data[f] = rgb[sel, j].astype(np.int64)
    if structured:
        data["columnIndex"], data["rowIndex"] = ci, ri
        data["sphericalInvalidState" if spherical else "cartesianInvalidState"] = \
            (~valid).astype(np.int64)
    if shuffle_seed is not None:
        order = np.random.default_rng([shuffle_seed, k]).permutation(data["intensity"].size)
        data = {f: a[order] for f, a in data.items()}
    node = libe57.StructureNode(imf)
    node.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid5(uuid.NAMESPACE_URL, f'scan{k}')}}}"))
    node.set("name", libe57.StringNode(imf, scan.name or f"scan {k + 1}"))
    pose = libe57.StructureNode(imf)
    pose.set("rotation", _struct(imf, dict(zip("wxyz", scan.rotation, strict=True))))
    pose.set("translation", _struct(imf, dict(zip("xyz", scan.translation, strict=True))))
    node.set("pose", pose)
    if structured:
        node.set("indexBounds", _struct(imf, {
            "rowMinimum": 0, "rowMaximum": rows - 1, "columnMinimum": 0,
            "columnMaximum": cols - 1, "returnMinimum": 0, "returnMaximum": 0}))
    node.set("intensityLimits", _struct(imf, {"intensityMinimum": 0.0,
                                              "intensityMaximum": 1.0}))
    if rgb is not None:
        node.set("colorLimits", _struct(imf, {f"{c}{e}": v for c in COLOURS
                                              for e, v in (("Minimum", 0), ("Maximum", 255))}))
    proto = libe57.StructureNode(imf)
    for f, a in data.items():
        if a.dtype.kind == "f":
            prec = libe57.E57_SINGLE if f == "intensity" else libe57.E57_DOUBLE
            lo, hi = (float(a.min()), float(a.max())) if a.size else (0.0, 0.0)
            if f == "intensity":
                lo, hi = 0.0, 1.0
            proto.set(f, libe57.FloatNode(imf, 0.0, prec, min(lo, 0.0), max(hi, 0.0)))
        else:
            hi = max(int(a.max()) if a.size else 0, 1)
            proto.set(f, libe57.IntegerNode(imf, 0, 0, hi))
    points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    node.set("points", points)
    imf.root()["data3D"].append(node)  # type: ignore[attr-defined]
    n = next(iter(data.values())).shape[0]
    cap = max(1, min(block_records, n))
    bufs_np = {f: np.empty(cap, dtype=np.float64 if a.dtype.kind == "f" else np.longlong)
               for f, a in data.items()}
    bufs = libe57.VectorSourceDestBuffer()
    for f, a in bufs_np.items():
        bufs.append(libe57.SourceDestBuffer(imf, f, a, cap, True, True))
    writer = points.writer(bufs)
    try:
        for start in range(0, n, cap):
            m = min(cap, n - start)
            for f, a in data.items():
                bufs_np[f][:m] = a[start:start + m]
            writer.write(m)
    finally:
        writer.close()
