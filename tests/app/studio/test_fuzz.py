"""Schema-driven fuzzing of the studio API (schemathesis against the app's own OpenAPI): no 5xx."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings

from app.studio.auth import hash_password, new_token, token_hash
from app.studio.server import create_app
from app.studio.settings import StudioSettings
from app.studio.store import Store

_DATA = Path(tempfile.mkdtemp(prefix="kinemesh-fuzz-"))
atexit.register(shutil.rmtree, _DATA, ignore_errors=True)
_SETTINGS = StudioSettings(data_dir=_DATA)
APP = create_app(_SETTINGS, setup_token="fuzz-setup-token", preview_relay=False)
_store = Store(_SETTINGS.database_path)
_user = _store.add_user("fuzzer", hash_password("fuzzing-password"), "admin")
_SCHEMA_TOKEN = new_token()
_store.add_login(token_hash(_SCHEMA_TOKEN), _user.id, new_token(), 3600)

schema = schemathesis.openapi.from_asgi(
    "/api/v1/openapi.json", APP, headers={"Authorization": f"Bearer {_SCHEMA_TOKEN}"}
)


def _fresh_token() -> str:
    """A login per case: a fuzzed logout revokes the token it was sent with."""
    token = new_token()
    _store.add_login(token_hash(token), _user.id, new_token(), 3600)
    return token


@schema.parametrize()
@settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case: schemathesis.Case) -> None:
    response = case.call(headers={"Authorization": f"Bearer {_fresh_token()}"})
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:300]}"
    )
