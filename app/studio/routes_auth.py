"""Accounts: first-run setup, login/logout, who am I, user management (admin)."""

from __future__ import annotations

import hmac
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from app.studio.auth import (
    PasswordPolicyError,
    check_password_policy,
    hash_password,
    new_token,
    token_hash,
    verify_password,
)
from app.studio.deps import COOKIE, AdminDep, SettingsDep, StoreDep, UserDep

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])

USERNAME = r"^[A-Za-z0-9_.@-]{2,64}$"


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
    user = store.add_user(body.username, hash_password(body.password), "admin")
    request.app.state.setup_token = None  # one-time
    return {"user": {"username": user.username, "role": user.role}, **_start_login(response, store, settings, user.id)}


@router.post("/login")
async def login(body: LoginRequest, response: Response, store: StoreDep, settings: SettingsDep) -> dict[str, Any]:
    user = store.get_user(body.username)
    # Verify against a dummy hash for unknown users so timing does not reveal which names exist.
    stored = user.password_hash if user else "scrypt$16384$8$1$00$00"
    if not verify_password(body.password, stored) or user is None:
        raise HTTPException(401, "wrong user name or password")
    return {"user": {"username": user.username, "role": user.role}, **_start_login(response, store, settings, user.id)}


@router.post("/logout")
async def logout(request: Request, response: Response, store: StoreDep, user: UserDep) -> dict[str, bool]:
    cookie = request.cookies.get(COOKIE)
    if cookie:
        store.delete_login(token_hash(cookie))
    response.delete_cookie(COOKIE, path="/")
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
async def add_user(body: UserCreate, store: StoreDep, user: AdminDep) -> dict[str, Any]:
    _policy(body.password, body.username)
    u = store.add_user(body.username, hash_password(body.password), body.role)
    return {"username": u.username, "role": u.role}
