"""Bearer tokens per furnace for the tile server, read from a TOML tokens file.

The file (``furnace serve STORE... --tokens tokens.toml``) has one table, ``tokens``, mapping a
token to the furnace ids it may see (``"*"`` = every furnace)::

    # tokens.toml: keep it readable by the server only
    [tokens]
    "plant-a-3f0c9e1d5b7a4c2e" = ["bf1", "bf2"]
    "sha256:2c26b46b68ffc68ff99b453c1d30413413422d706483bfa0f98a5e886266e7ae" = ["bf3"]
    "inspector-9d8e7f6a5b4c3d2e" = ["*"]

A key ``sha256:<hex>`` is a token given by its SHA-256 digest (so the file need not hold the
secret itself). Clients send ``Authorization: Bearer <token>``. With a tokens file, a request
without a known token gets 401, and a furnace the token does not list answers 404, exactly like
an unknown one, so one tenant cannot learn another's furnace ids. Tokens are compared by their
digests (a dictionary lookup on SHA-256), never by a prefix.
"""

from __future__ import annotations

import hashlib
import logging
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from furnace_wall.storage.errors import JobError

log = logging.getLogger(__name__)

__all__ = ["ALL_FURNACES", "TokenTable"]

#: the grant of a ``"*"`` entry
ALL_FURNACES = "*"

_HEX64 = re.compile(r"[0-9a-f]{64}")


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass(frozen=True, slots=True)
class TokenTable:
    """Which furnace ids each token may see, keyed by the token's SHA-256 hex digest."""

    grants: Mapping[str, frozenset[str]]

    @classmethod
    def from_mapping(cls, tokens: Mapping[str, Iterable[str]], *,
                     where: str = "tokens") -> TokenTable:
        """Build from ``{token or "sha256:<hex>": [furnace id, ...]}``.

        Raises
        ------
        JobError
            On an empty or blank token, a bad digest or a grant that is not a list of strings.
        """
        grants: dict[str, frozenset[str]] = {}
        for key, ids in tokens.items():
            if not isinstance(key, str) or not key.strip() or key != key.strip():
                raise JobError(f"{where}: a token must be a non-empty string without spaces")
            if key.startswith("sha256:"):
                digest = key[len("sha256:"):].lower()
                if not _HEX64.fullmatch(digest):
                    raise JobError(f"{where}: {key[:15]}...: not a SHA-256 hex digest")
            else:
                digest = _digest(key)
            # a list, not any iterable: a TOML table or string would iterate as ids
            if not isinstance(ids, list | tuple | frozenset | set) or not all(
                    isinstance(i, str) for i in ids):
                raise JobError(f"{where}: the grant of a token must be a list of furnace ids")
            grants[digest] = grants.get(digest, frozenset()) | frozenset(ids)
        return cls(grants)

    @classmethod
    def load(cls, path: str | Path) -> TokenTable:
        """Read a tokens file (TOML, UTF-8, a leading byte-order mark allowed; see the module
        docstring).

        Raises
        ------
        JobError
            When the file cannot be read or is not a valid tokens file (names the file, and the
            line for TOML errors).
        """
        try:
            with open(path, "rb") as f:
                raw = f.read()
        except OSError as exc:
            raise JobError(f"{path}: cannot read the tokens file: "
                           f"{exc.strerror or type(exc).__name__}") from exc
        try:
            text = raw.decode("utf-8").removeprefix("\ufeff")
        except UnicodeDecodeError as exc:
            line = raw[:exc.start].count(b"\n") + 1
            raise JobError(f"{path}:{line}: not UTF-8 text (byte {exc.start})") from exc
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise JobError(f"{path}: not TOML: {exc}") from exc
        tokens = data.get("tokens")
        if not isinstance(tokens, dict):
            raise JobError(f"{path}: no [tokens] table")
        return cls.from_mapping(tokens, where=str(path))

    def check_ids(self, known: Iterable[str]) -> list[str]:
        """Furnace ids the table grants that are not served (logged; returned for tests)."""
        known = set(known)
        unknown = sorted({i for ids in self.grants.values() for i in ids}
                         - known - {ALL_FURNACES})
        if unknown:
            log.warning("tokens file grants furnaces not served: %s", ", ".join(unknown))
        return unknown

    def allowed(self, authorization: str | None) -> frozenset[str] | None:
        """The furnace ids an ``Authorization`` header grants, or None when it grants nothing.

        A grant containing ``"*"`` means every furnace.
        """
        if not authorization:
            return None
        scheme, _, token = authorization.partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            return None
        return self.grants.get(_digest(token))
