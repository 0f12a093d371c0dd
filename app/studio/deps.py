"""Request dependencies: the store, the logged-in user, role checks, CSRF."""

from __future__ import annotations

import hmac
from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from starlette.requests import HTTPConnection

from app.studio.auth import role_allows, token_hash
from app.studio.settings import StudioSettings
from app.studio.store import Store, User

COOKIE = "kinemesh_session"
MAX_ID = 2**62
# Row ids in paths: bounded so SQLite's 64-bit integers always hold them.
RowId = Annotated[int, Path(ge=1, le=MAX_ID)]
_SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_settings(request: Request) -> StudioSettings:
    return request.app.state.settings


StoreDep = Annotated[Store, Depends(get_store)]
SettingsDep = Annotated[StudioSettings, Depends(get_settings)]


def login_of(connection: HTTPConnection, store: Store) -> tuple[User, str | None] | None:
    """The user of a request's Bearer token or login cookie, and the login's CSRF token (None for a Bearer
    token); None without a valid login. Checks no CSRF: :func:`current_user` does for state changes."""
    auth = connection.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        found = store.get_login(token_hash(auth[7:].strip()))
        return None if found is None else (found[0], None)
    cookie = connection.cookies.get(COOKIE)
    if not cookie:
        return None
    return store.get_login(token_hash(cookie))


def current_user(request: Request, store: StoreDep) -> User:
    """The user of a login cookie (with CSRF check on state changes) or of a Bearer token."""
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        found = store.get_login(token_hash(auth[7:].strip()))
        if found is None:
            raise HTTPException(401, "the access token is unknown or expired: log in again")
        return found[0]
    cookie = request.cookies.get(COOKIE)
    if not cookie:
        raise HTTPException(401, "please log in")
    found = store.get_login(token_hash(cookie))
    if found is None:
        raise HTTPException(401, "your login has expired: please log in again")
    user, csrf = found
    if request.method not in _SAFE_METHODS:
        sent = request.headers.get("x-csrf-token", "")
        if not hmac.compare_digest(sent.encode(), csrf.encode()):
            raise HTTPException(403, "this request did not come from the studio page (missing CSRF token): reload it")
    return user


UserDep = Annotated[User, Depends(current_user)]


def require(role: str) -> Callable[[User], User]:
    def check(user: UserDep) -> User:
        if not role_allows(user.role, role):
            raise HTTPException(403, f"your account ({user.role}) may not do this: it needs the {role} role")
        return user

    return check


ViewerDep = Annotated[User, Depends(require("viewer"))]
OperatorDep = Annotated[User, Depends(require("operator"))]
AdminDep = Annotated[User, Depends(require("admin"))]
