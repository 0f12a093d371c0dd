"""Operator accounts: scrypt password hashes, login sessions, CSRF tokens, roles.

* Passwords are hashed with scrypt (n=2^14, r=8, p=1, 16-byte salt), stored as
  ``scrypt$n$r$p$salt_hex$hash_hex`` and compared in constant time.
* Login sessions are random 32-byte tokens; only their SHA-256 is stored, so a stolen database does
  not hand out sessions. The browser keeps the token in an HttpOnly, SameSite=Strict cookie, and every
  state-changing request must echo the session's CSRF token in the ``X-CSRF-Token`` header.
* Scripts authenticate with ``Authorization: Bearer <session token>`` (no cookie, so no CSRF risk).
* Roles: ``admin`` (everything, users), ``operator`` (run sessions), ``viewer`` (read-only monitoring).
* There is no default password: on first run the studio prints a one-time setup token that creates the
  admin account.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

ROLES = ("admin", "operator", "viewer")
_N, _R, _P = 2**14, 8, 1
MIN_PASSWORD_LENGTH = 10


class PasswordPolicyError(ValueError):
    """The chosen password is not acceptable; the message says why."""


def check_password_policy(password: str, username: str) -> None:
    if len(password) < MIN_PASSWORD_LENGTH:
        raise PasswordPolicyError(f"the password needs at least {MIN_PASSWORD_LENGTH} characters")
    if password.lower() == username.lower():
        raise PasswordPolicyError("the password must differ from the user name")


def hash_password(password: str) -> str:
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=_N, r=_R, p=_P, dklen=32)
    return f"scrypt${_N}${_R}${_P}${salt.hex()}${digest.hex()}"


def verify_password(password: str, stored: str) -> bool:
    try:
        kind, n, r, p, salt_hex, hash_hex = stored.split("$")
        if kind != "scrypt":
            return False
        digest = hashlib.scrypt(
            password.encode(), salt=bytes.fromhex(salt_hex), n=int(n), r=int(r), p=int(p), dklen=len(hash_hex) // 2
        )
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(digest.hex(), hash_hex)


def new_token() -> str:
    return secrets.token_urlsafe(32)


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def role_allows(role: str, needed: str) -> bool:
    """``admin`` ⊇ ``operator`` ⊇ ``viewer``."""
    return ROLES.index(role) <= ROLES.index(needed)
