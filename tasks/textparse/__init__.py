"""Numba kernels over byte buffers of PTX text: line scanning, point-line parsing, formatting.

Each a kernel ``_foo`` with a typed wrapper ``foo`` beside it, in a module of what it does:

- :mod:`~furnace_wall.tasks.textparse.scanning`, line scanning for the index pass:
  :func:`find_byte`, :func:`skip_whitespace` and :func:`record_line_starts`, which walks a
  buffer counting newlines (vectorised over slices) and records the byte offset of every
  ``step``-th line start;
- :mod:`~furnace_wall.tasks.textparse.numbers` and :mod:`~furnace_wall.tasks.textparse.points`,
  parsing: :func:`parse_floats` (one header line) and :func:`parse_point_lines` (the point lines
  of one chunk: ``x y z intensity [r g b]``, transformed to world and missing returns marked);
- :mod:`~furnace_wall.tasks.textparse.writer`, formatting for the writer:
  :func:`format_point_lines`, fixed-point decimals into a preallocated ``uint8`` buffer;
- :mod:`~furnace_wall.tasks.textparse.codes`, what they share: error codes, exceptions, bytes.

Numbers are parsed from bytes (sign, digits, ``.``, fraction, optional exponent) into an int64
mantissa of up to 18 significant digits and a decimal exponent. When the mantissa is below 2**53
and the exponent within +-22 (every token a PTX writer with <= 15 significant digits produces,
such as ``637012.240000``), one exact float operation gives the correctly rounded double
(Clinger's fast path). Otherwise the product mantissa x 10**exponent is formed in double-double
arithmetic from a table of 10**k split into two doubles, which is correctly rounded unless the
exact value lies within about 1e-30 (relative) of a rounding tie; digits past the 18th significant
one are dropped, and results in the subnormal range (below 2.2e-308) may be one unit in the last
place off. ``nan``, ``inf`` and ``infinity`` (any case, signed) parse to NaN/inf so that callers
can say "not finite" rather than "not a number".

Parse errors are reported as :class:`TextParseError` carrying the 0-based line index within the
buffer; the storage layer turns it into a file name and a 1-based line number.
"""

from furnace_wall.tasks.textparse.codes import PointFormatError, TextParseError
from furnace_wall.tasks.textparse.numbers import parse_floats
from furnace_wall.tasks.textparse.points import (
    ParsedPoints,
    empty_points,
    parse_leading_point_lines,
    parse_point_lines,
)
from furnace_wall.tasks.textparse.scanning import (
    find_byte,
    record_line_starts,
    rfind_byte,
    skip_whitespace,
)
from furnace_wall.tasks.textparse.writer import format_line_bytes, format_point_lines

__all__ = [
    "TextParseError",
    "PointFormatError",
    "ParsedPoints",
    "find_byte",
    "rfind_byte",
    "skip_whitespace",
    "record_line_starts",
    "parse_floats",
    "parse_point_lines",
    "parse_leading_point_lines",
    "empty_points",
    "format_point_lines",
    "format_line_bytes",
]
