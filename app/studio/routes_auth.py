"""Accounts: first-run setup, login/logout, who am I, user management (admin)."""

from __future__ import annotations

import hmac
import math
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from app.studio.auth import (
    LoginThrottle,
    PasswordHasher,
    PasswordPolicyError,
    check_password_policy,
    new_token,
    token_hash,
)
from app.studio.deps import COOKIE, AdminDep, SettingsDep, StoreDep, UserDep

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])

USERNAME = r"^[A-Za-z0-9_.@-]{2,64}$"
# Same scrypt cost as a real hash: unknown users take as long to refuse as known ones.
_DUMMY_HASH = "scrypt$16384$8$1$00$00"


class SetupRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    setup_token: str = Field(min_length=1, max_length=200)
    username: str = Field(pattern=USERNAME)
    password: str = Field(min_length=1, max_length=200)


class LoginRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=200)


class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(pattern=USERNAME)
    password: str = Field(min_length=1, max_length=200)
    role: Literal["admin", "operator", "viewer"]


def _policy(password: str, username: str) -> None:
    try:
        check_password_policy(password, username)
    except PasswordPolicyError as exc:
        raise HTTPException(422, str(exc)) from None


def _hasher(request: Request) -> PasswordHasher:
    hasher: PasswordHasher = request.app.state.password_hasher
    return hasher


def _client_address(request: Request) -> str:
    # uvicorn puts the X-Forwarded-For address here when the request comes from a trusted proxy
    # (--forwarded-allow-ips, loopback by default): behind a reverse proxy this is the real client.
    return request.client.host if request.client else "unknown"


def _start_login(response: Response, store: StoreDep, settings: SettingsDep, user_id: int) -> dict[str, str]:
    token, csrf = new_token(), new_token()
    store.add_login(token_hash(token), user_id, csrf, settings.session_ttl_s)
    response.set_cookie(
        COOKIE,
        token,
        max_age=int(settings.session_ttl_s),
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,
        path="/",
    )
    return {"access_token": token, "csrf_token": csrf}


@router.get("/state")
async def state(request: Request, store: StoreDep) -> dict[str, Any]:
    """Public: whether the studio still needs its first admin (the page shows the setup form then)."""
    return {"needs_setup": store.user_count() == 0}


@router.post("/setup")
async def setup(
    body: SetupRequest, request: Request, response: Response, store: StoreDep, settings: SettingsDep
) -> dict[str, Any]:
    expected = request.app.state.setup_token
    if store.user_count() > 0:
        raise HTTPException(409, "the studio already has an administrator: log in instead")
    if not expected or not hmac.compare_digest(body.setup_token.encode(), expected.encode()):
        raise HTTPException(403, "wrong setup token: use the one printed when the studio started")
    _policy(body.password, body.username)
    password_hash = await _hasher(request).hash(body.password)
    # Checked again after the (off-loop) hash: of two setups racing with the token, only the first makes an admin.
    # Nothing awaits between this check and the insert, so no other request runs in between.
    if store.user_count() > 0 or request.app.state.setup_token is None:
        raise HTTPException(409, "the studio already has an administrator: log in instead")
    user = store.add_user(body.username, password_hash, "admin")
    request.app.state.setup_token = None  # one-time
    return {"user": {"username": user.username, "role": user.role}, **_start_login(response, store, settings, user.id)}


@router.post("/login")
async def login(
    body: LoginRequest, request: Request, response: Response, store: StoreDep, settings: SettingsDep
) -> dict[str, Any]:
    users: LoginThrottle = request.app.state.login_throttle_users
    addresses: LoginThrottle = request.app.state.login_throttle_addresses
    user_key, addr_key = f"user:{body.username.lower()}", f"addr:{_client_address(request)}"
    # Locked out: refused before the hash is computed, whatever the password (the right one too).
    wait = max(users.retry_after(user_key), addresses.retry_after(addr_key))
    if wait > 0:
        seconds = math.ceil(wait)
        raise HTTPException(
            429,
            f"too many failed logins: try again in {seconds} s",
            headers={"Retry-After": str(seconds)},
        )
    user = store.get_user(body.username)
    # Verify against a dummy hash for unknown users so timing does not reveal which names exist.
    stored = user.password_hash if user else _DUMMY_HASH
    if not await _hasher(request).verify(body.password, stored) or user is None:
        users.failed(user_key)
        addresses.failed(addr_key)
        raise HTTPException(401, "wrong user name or password")
    users.succeeded(user_key)
    addresses.succeeded(addr_key)
    return {"user": {"username": user.username, "role": user.role}, **_start_login(response, store, settings, user.id)}


@router.post("/logout")
async def logout(request: Request, response: Response, store: StoreDep, user: UserDep) -> dict[str, bool]:
    """End the login that made this request: its bearer token or its cookie stops working now."""
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        store.delete_login(token_hash(auth[7:].strip()))
    cookie = request.cookies.get(COOKIE)
    if cookie:
        store.delete_login(token_hash(cookie))
    response.delete_cookie(
        COOKIE, path="/", httponly=True, samesite="strict", secure=request.app.state.settings.cookie_secure
    )
    return {"ok": True}


@router.get("/me")
async def me(request: Request, store: StoreDep, user: UserDep) -> dict[str, Any]:
    cookie = request.cookies.get(COOKIE)
    csrf = None
    if cookie:
        found = store.get_login(token_hash(cookie))
        csrf = found[1] if found else None
    return {"username": user.username, "role": user.role, "csrf_token": csrf}


@router.get("/users")
async def users(store: StoreDep, user: AdminDep) -> dict[str, Any]:
    return {"users": store.list_users()}


@router.post("/users", status_code=201)
async def add_user(body: UserCreate, request: Request, store: StoreDep, user: AdminDep) -> dict[str, Any]:
    _policy(body.password, body.username)
    u = store.add_user(body.username, await _hasher(request).hash(body.password), body.role)
    return {"username": u.username, "role": u.role}
