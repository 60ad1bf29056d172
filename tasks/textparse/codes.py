"""What the text kernels share: the error codes they return, the exceptions their wrappers raise
and the message of a bad token, the bytes they look for, and the checks of a buffer and a
range in it.
"""

from __future__ import annotations

import numpy as np

# error codes the kernels return (0 = fine)
OK = 0
ERR_NOT_A_NUMBER = 1
ERR_BINARY = 2
ERR_VALUE_COUNT = 3
ERR_NOT_FINITE = 4
ERR_COLOUR = 5
ERR_LINE_COUNT = 6
ERR_TOO_MANY = 7
# writer error codes
ERR_ROUNDS_TO_ZERO = 10
ERR_OUT_OF_RANGE = 11


_NL = 10
_CR = 13
_SP = 32
_TAB = 9


class TextParseError(ValueError):
    """Bad text in a buffer: ``line_index`` is the 0-based line within the buffer parsed."""

    def __init__(self, line_index: int, message: str, code: int = 0) -> None:
        self.line_index = int(line_index)
        self.message = message
        self.code = int(code)  #: one of the ``ERR_*`` codes (0 when not from a kernel)
        super().__init__(f"line index {line_index}: {message}")


class PointFormatError(ValueError):
    """A point the writer cannot format; ``point`` is its index in the arrays given."""

    def __init__(self, point: int, message: str) -> None:
        self.point = int(point)
        super().__init__(message)


def _token(buf: np.ndarray, pos: int, limit: int = 40) -> str:
    """The token at ``pos`` (up to whitespace), decoded for a message."""
    end = pos
    n = buf.size
    while end < n and end - pos < limit and buf[end] not in (_SP, _TAB, _CR, _NL):
        end += 1
    return bytes(buf[pos:end]).decode("latin-1")


def _token_message(buf: np.ndarray, pos: int, code: int) -> str:
    if code == ERR_BINARY:
        j = pos
        while j < buf.size and not _is_control_py(int(buf[j])):
            j += 1
        byte = int(buf[j]) if j < buf.size else 0
        return f"binary data (byte 0x{byte:02x}): this is not PTX text"
    return f"{_token(buf, pos)!r} is not a number"


def _is_control_py(c: int) -> bool:
    return (c < 32 and c not in (_TAB, _NL, _CR)) or c == 127


def _as_buffer(text: bytes | np.ndarray) -> np.ndarray:
    if isinstance(text, np.ndarray):
        _check_buffer(text)
        return text
    # writable, like every other buffer here, so the kernels compile once (numba specialises
    # on read-only arrays)
    return np.frombuffer(bytearray(text), dtype=np.uint8)


def _check_buffer(buf: np.ndarray) -> None:
    if not isinstance(buf, np.ndarray) or buf.dtype != np.uint8 or buf.ndim != 1:
        raise ValueError("expected a 1-D uint8 array of bytes")


def _clip(buf: np.ndarray, start: int, end: int) -> tuple[int, int]:
    if not 0 <= start <= end <= buf.size:
        raise ValueError(f"range [{start}, {end}) is outside the buffer of {buf.size} bytes")
    return int(start), int(end)
