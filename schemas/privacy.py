"""Collector pseudonyms (privacy v1, ``schemas/privacy_v1.md``).

A collector id (a person) never leaves ingest in the clear: outputs carry
``pseudonym(raw_id, secret)`` = ``"anon-"`` + the first 16 hex digits (64 bits) of
HMAC-SHA256(key=secret, msg=raw_id as UTF-8). Keyed, so that nobody without the secret can test a
guessed id against a pseudonym (a plain hash of a short id is reversed by trying them all); stable,
so that the same collector gets the same pseudonym in every session and dataset made with the same
secret.
"""

from __future__ import annotations

import hashlib
import hmac
import re

PREFIX = "anon-"
HEX_DIGITS = 16
MIN_SECRET_BYTES = 16
PSEUDONYM_RE = re.compile(rf"^{PREFIX}[0-9a-f]{{{HEX_DIGITS}}}$")
SECRET_ENV = "UMI_PSEUDONYM_SECRET"


def _key(secret: bytes | str) -> bytes:
    key = secret.encode("utf-8") if isinstance(secret, str) else bytes(secret)
    if len(key) < MIN_SECRET_BYTES:
        raise ValueError(
            f"pseudonym secret too short ({len(key)} bytes; at least {MIN_SECRET_BYTES}): "
            f"use a long random string, e.g. `python -c 'import secrets; print(secrets.token_hex(32))'`"
        )
    return key


def pseudonym(raw_id: str, secret: bytes | str) -> str:
    """``anon-`` + 16 lowercase hex digits; the same ``(raw_id, secret)`` always gives the same."""
    if not isinstance(raw_id, str) or not raw_id:
        raise ValueError("collector id must be a non-empty string")
    digest = hmac.new(_key(secret), raw_id.encode("utf-8"), hashlib.sha256).hexdigest()
    return PREFIX + digest[:HEX_DIGITS]


def is_pseudonym(value: str) -> bool:
    return bool(PSEUDONYM_RE.match(value or ""))
