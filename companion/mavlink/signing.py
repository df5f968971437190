"""MAVLink 2 signing keys: the one key-file reader, used by the companion and the SITL alike."""

from __future__ import annotations

import hashlib
from pathlib import Path

KEY_BYTES = 32
_HEX_DIGITS = 2 * KEY_BYTES


def load_signing_key(path: Path | str) -> bytes:
    """The 32-byte secret key held by the file at `path`.

    The file holds 32 raw bytes, or 64 hex digits (surrounding whitespace ignored), or a passphrase that is
    hashed with SHA-256 (as MAVProxy's `signing setup` does). Raises ValueError naming the file when it
    cannot be read or is empty.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"signing key file {p}: {exc.strerror}") from None
    if len(raw) == KEY_BYTES:
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if len(text) == _HEX_DIGITS:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass  # 64 characters that are not hex: a passphrase
    if not text:
        raise ValueError(f"signing key file {p} is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()
