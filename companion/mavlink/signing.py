"""MAVLink 2 signing, the one place the companion and the SITL share: the key file (reading it strictly,
writing a new one) and how a pymavlink codec is set up to sign and to verify.

Verification follows MAVLink's signing guide: a frame is trusted only after its signature verifies, and only
a verified frame may advance its stream's timestamp (`verify_signature_first`). One `SigningKey` holds one
stream-timestamp table; every link given the same `SigningKey` shares it (as ArduPilot keeps one table for
all its links), so a signed frame captured on one link and replayed on another is an old timestamp there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import secrets
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

KEY_BYTES = 32
_HEX_DIGITS = 2 * KEY_BYTES
_SIGNING_EPOCH_UNIX_S = 1420070400  # MAVLink 2 signing timestamps count 10 us units since 2015-01-01
_LINK_ID_OFFSET = -13  # the signature block as pymavlink reads it: link id, 6-byte timestamp, 6-byte signature

StreamKey = tuple[int, int, int]  # (link id, system id, component id) of a signed stream


@dataclasses.dataclass(frozen=True, eq=False)
class SigningKey:
    """A secret key and the stream-timestamp table (10 us units since 2015-01-01, per (link id, system,
    component)) of every link it is given to. The table is mutable by design: it is the replay guard."""

    secret: bytes
    stream_timestamps: dict[StreamKey, int] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != KEY_BYTES:
            raise ValueError(f"a MAVLink signing key is {KEY_BYTES} bytes")


def signing_timestamp_now() -> int:
    """The current MAVLink 2 signing timestamp (10 us units since 2015-01-01 00:00 UTC)."""
    return int(max(time.time() - _SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)


def enable_signing(
    mav: Any, key: SigningKey, link_id: int, allow_unsigned: Callable[[Any, int], bool] | None = None
) -> None:
    """Make pymavlink codec `mav` sign what it sends with `key` under `link_id` and verify what it receives
    against `key`'s shared table. `allow_unsigned(mav, msg_id)`: pymavlink's callback, asked for an unsigned
    frame and for one that failed verification (None rejects both)."""
    s = mav.signing
    s.secret_key = key.secret
    s.sign_outgoing = True
    s.link_id = link_id
    s.timestamp = max(s.timestamp, signing_timestamp_now())
    s.allow_unsigned_callback = allow_unsigned
    s.stream_timestamps = key.stream_timestamps
    verify_signature_first(mav)


def verify_signature_first(mav: Any) -> None:
    """Let only a frame whose signature verifies move its stream's timestamp in pymavlink codec `mav`.

    pymavlink (2.4.50, `MAVLink.check_signature`) stores the frame's timestamp in
    `signing.stream_timestamps` BEFORE it compares the signature, so one frame with a garbage signature and a
    timestamp near 2**48 makes every genuine later frame of that stream "old" and cuts the link. This wraps
    pymavlink's own check (its HMAC, its replay rule) and puts the stream's entry and `signing.timestamp`
    back as they were when the check fails."""
    check = mav.check_signature
    if getattr(check, "_verifies_first", False):
        return

    def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        s = mav.signing
        stream: StreamKey = (msgbuf[_LINK_ID_OFFSET], src_system, src_component)
        had_stream = stream in s.stream_timestamps
        stream_before = s.stream_timestamps.get(stream, 0)
        timestamp_before = s.timestamp
        if check(msgbuf, src_system, src_component):
            return True
        if had_stream:
            s.stream_timestamps[stream] = stream_before
        else:
            s.stream_timestamps.pop(stream, None)
        s.timestamp = timestamp_before
        return False

    check_signature._verifies_first = True  # type: ignore[attr-defined]
    mav.check_signature = check_signature


def check_key_file(path: Path | str) -> Path:
    """`path` as a Path when it is a regular key file that only its owner may read or write; else ValueError
    naming the file and the problem in one line."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ValueError(f"signing key file {p} does not exist (create one with `uam keygen {p}`)") from None
    except OSError as exc:
        raise ValueError(f"signing key file {p}: {exc.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"signing key file {p} is a directory, not a key file")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"signing key file {p} is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise ValueError(
            f"signing key file {p} is accessible by group or others (mode {mode:04o}); run `chmod 600 {p}`"
        )
    return p


def load_signing_key(path: Path | str) -> bytes:
    """The 32-byte secret key held by the file at `path`.

    The file holds 32 raw bytes, or 64 hex digits (surrounding whitespace ignored; what `uam keygen` writes),
    or a passphrase that is hashed with SHA-256 (as MAVProxy's `signing setup` does). Raises ValueError naming
    the file and the problem when it is missing, not a regular file, accessible by group or others,
    unreadable or empty.
    """
    p = check_key_file(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"signing key file {p} cannot be read: {exc.strerror}") from None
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


def key_file_text(key: bytes) -> str:
    """A key as a key file holds it: 64 hex digits and a newline."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a MAVLink signing key is {KEY_BYTES} bytes, not {len(key)}")
    return key.hex() + "\n"


def write_new_key(path: Path | str, force: bool = False) -> Path:
    """Write a new random key to `path` with mode 0600 (created so, never readable by anyone else even for a
    moment) and return the path. An existing file is refused (FileExistsError) unless `force`: then the key
    goes to a new file beside it first, which is renamed over the old one (the path never holds a partial
    key)."""
    p = Path(path)
    target = p.with_name(f".{p.name}.{secrets.token_hex(8)}.tmp") if force else p
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(key_file_text(secrets.token_bytes(KEY_BYTES)))
            f.flush()
            os.fsync(f.fileno())
        if force:
            os.replace(target, p)
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    return p
