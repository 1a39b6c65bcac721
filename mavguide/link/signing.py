"""MAVLink 2 message signing: the key file and setting up a pymavlink ``MAVLink`` object (pure).

- Key file: 64 hexadecimal characters are the 32-byte secret key itself; anything else is a
  passphrase whose SHA-256 is the key, as MAVProxy's ``signing setup PASSPHRASE`` derives it
  (``MAVProxy/modules/mavproxy_signing.py``), so one file works for both.
- Accepted unsigned: RADIO_STATUS (109) and RADIO (166) only, from SiK radios that cannot sign
  (ArduPilot ``GCS_Signing.cpp`` ``accept_unsigned_callback`` ``accept_list``; the MAVLink
  guide's suggested rule).  Everything else unsigned or wrongly signed is refused; pymavlink
  counts it in ``mav.signing.reject_count`` (wrong signatures also in ``badsig_count``).
- Timestamp: 10 µs units since 2015-01-01 00:00 UTC (MAVLink signing spec), from the caller's
  wall clock (``unix_time_s``), so this module reads no clock.

>>> len(key_from_text("a" * 64)), key_from_text("a" * 64)[:2]
(32, b'\\xaa\\xaa')
>>> key_from_text("secret") == key_from_text("  secret\\n")
True
"""

from __future__ import annotations

import hashlib
import string
from typing import Any

__all__ = ["ACCEPT_UNSIGNED", "SIGNING_EPOCH_UNIX_S", "enable_signing", "key_from_text", "signing_timestamp"]

#: message ids accepted without a signature (RADIO_STATUS, RADIO)
ACCEPT_UNSIGNED = frozenset({109, 166})
#: 2015-01-01T00:00:00Z as a Unix time (s)
SIGNING_EPOCH_UNIX_S = 1_420_070_400


def key_from_text(text: str) -> bytes:
    """The 32-byte secret key of a key file's text.

    Parameters
    ----------
    text : str
        The file's content: 64 hexadecimal characters are the key itself; anything else is a
        passphrase whose SHA-256 is the key (MAVProxy's ``signing setup PASSPHRASE``). Surrounding
        whitespace is ignored.

    Returns
    -------
    bytes
        The 32-byte key.

    Raises
    ------
    ValueError
        For an empty file.
    """
    t = text.strip()
    if not t:
        raise ValueError("signing key file is empty")
    if len(t) == 64 and all(c in string.hexdigits for c in t):
        return bytes.fromhex(t)
    return hashlib.sha256(t.encode()).digest()


def signing_timestamp(unix_time_s: float) -> int:
    """The MAVLink 2 signing timestamp of a Unix time.

    Parameters
    ----------
    unix_time_s : float
        Seconds since 1970-01-01 UTC (the wall clock).

    Returns
    -------
    int
        10 µs units since 2015-01-01 00:00 UTC (never negative).
    """
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 1e5))


def enable_signing(mav: Any, key: bytes, *, unix_time_s: float, link_id: int = 0) -> None:
    """Sign everything ``mav`` sends, and refuse unsigned or wrongly signed input.

    Unsigned RADIO_STATUS and RADIO (:data:`ACCEPT_UNSIGNED`) are still accepted: SiK radios cannot
    sign them.

    Parameters
    ----------
    mav : pymavlink MAVLink
        The dialect object of the link.
    key : bytes
        The 32-byte secret key (:func:`key_from_text`).
    unix_time_s : float
        The wall clock now (s since 1970): the first outgoing timestamp.
    link_id : int, optional
        The link id of the signature (0–255).

    Raises
    ------
    ValueError
        For a key that is not 32 bytes.
    """
    if len(key) != 32:
        raise ValueError("a MAVLink 2 signing key has 32 bytes")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = True
    mav.signing.link_id = int(link_id) & 0xFF
    mav.signing.timestamp = signing_timestamp(unix_time_s)
    mav.signing.allow_unsigned_callback = lambda _mav, msg_id: int(msg_id) in ACCEPT_UNSIGNED
