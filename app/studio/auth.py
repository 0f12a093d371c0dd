"""Operator accounts: scrypt password hashes, login sessions, CSRF tokens, roles.

* Passwords are hashed with scrypt (n=2^14, r=8, p=1, 16-byte salt), stored as
  ``scrypt$n$r$p$salt_hex$hash_hex`` and compared in constant time.
* Login sessions are random 32-byte tokens; only their SHA-256 is stored, so a stolen database does
  not hand out sessions. The browser keeps the token in an HttpOnly, SameSite=Strict cookie, and every
  state-changing request must echo the session's CSRF token in the ``X-CSRF-Token`` header.
* Scripts authenticate with ``Authorization: Bearer <session token>`` (no cookie, so no CSRF risk). Logging out
  deletes the login that made the request, so its token (bearer or cookie) stops working at once.
* Hashing takes tens of milliseconds of CPU and 16 MiB: :class:`PasswordHasher` runs it on a small thread
  pool, never on the event loop, and bounds how many run at once.
* :class:`LoginThrottle` refuses logins for a while after repeated failures, per user name and per client
  address, with a delay that doubles with each further failure; the right password is refused too until the
  delay ends, and a success clears the user's and the address's record.
* Roles: ``admin`` (everything, users), ``operator`` (run sessions), ``viewer`` (read-only monitoring).
* There is no default password: on first run the studio prints a one-time setup token that creates the
  admin account.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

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


class PasswordHasher:
    """scrypt on a dedicated pool of ``workers`` threads (hashlib releases the GIL while it hashes).

    Requests beyond the pool's size wait in its queue, so 40 concurrent logins cost 40 hashes' time in total but
    never block the event loop, and at most ``workers`` x 16 MiB of scrypt memory is in use.
    """

    def __init__(self, workers: int = 2) -> None:
        self.workers = workers
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def _executor(self) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None:  # first use, or used again after close() (an app served twice)
                self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="password-hash")
            return self._pool

    async def hash(self, password: str) -> str:
        return await asyncio.get_running_loop().run_in_executor(self._executor(), hash_password, password)

    async def verify(self, password: str, stored: str) -> bool:
        return await asyncio.get_running_loop().run_in_executor(self._executor(), verify_password, password, stored)

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


@dataclass
class _Failures:
    count: int
    last: float
    locked_until: float


class LoginThrottle:
    """Failed logins per key (``user:<name>``, ``addr:<ip>``) within ``window_s``, and the lockouts they cause.

    A key may fail ``free`` times; each further failure locks it for ``base_s * 2**(n - free - 1)`` seconds (at
    most ``max_s``). Records older than ``window_s`` since their last failure are forgotten; at most
    ``max_keys`` keys are kept (the oldest dropped first), so a flood of invented user names cannot grow memory.
    Thread-safe; ``clock`` is injectable for tests.
    """

    def __init__(
        self,
        *,
        free: int,
        base_s: float,
        max_s: float,
        window_s: float,
        max_keys: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.free, self.base_s, self.max_s, self.window_s = free, base_s, max_s, window_s
        self.max_keys = max_keys
        self._clock = clock
        self._lock = threading.Lock()
        self._keys: OrderedDict[str, _Failures] = OrderedDict()

    def retry_after(self, *keys: str) -> float:
        """Seconds until every one of ``keys`` may try again (0: not locked)."""
        now = self._clock()
        with self._lock:
            waits = [f.locked_until - now for k in keys if (f := self._current(k, now)) is not None]
        return max([0.0, *waits])

    def failed(self, *keys: str) -> None:
        now = self._clock()
        with self._lock:
            for k in keys:
                f = self._current(k, now) or _Failures(0, now, 0.0)
                f.count += 1
                f.last = now
                over = f.count - self.free
                if over > 0:
                    f.locked_until = now + min(self.max_s, self.base_s * 2.0 ** (over - 1))
                self._keys[k] = f
                self._keys.move_to_end(k)
            while len(self._keys) > self.max_keys:
                self._keys.popitem(last=False)

    def succeeded(self, *keys: str) -> None:
        with self._lock:
            for k in keys:
                self._keys.pop(k, None)

    def _current(self, key: str, now: float) -> _Failures | None:
        f = self._keys.get(key)
        if f is not None and now - f.last > self.window_s and now >= f.locked_until:
            del self._keys[key]
            return None
        return f
