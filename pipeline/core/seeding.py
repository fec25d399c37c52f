"""Seeds derived from names, so that a piece of work draws the same numbers whatever else runs.

Two derivations, each kept bit for bit as the artifacts were made with it:

- :func:`keyed_seed` — ``(seed · 1,000,003 + crc32(key)) mod 2^bits``: per link (surface
  samples), per hand (prior samples), per object (partial-view directions).
- :func:`digest_seed` — the first 8 bytes (little-endian) of ``sha256(sep.join(parts))``: per
  (hand, object) pair in synthesis, per shape in the encoder corpus and its hold-out split.
"""

from __future__ import annotations

import hashlib
import zlib


def keyed_seed(seed: int, key: str, bits: int = 32) -> int:
    """``(seed · 1,000,003 + crc32(key)) mod 2^bits`` — stable across runs and orders."""
    return (seed * 1_000_003 + zlib.crc32(key.encode())) % (2 ** bits)


def digest_seed(*parts: object, sep: str = ":") -> int:
    """A 64-bit unsigned integer from ``sha256(sep.join(str(p) for p in parts))``."""
    text = sep.join(str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
