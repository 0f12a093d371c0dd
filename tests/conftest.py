"""Shared test configuration."""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("kinemesh", deadline=None, max_examples=150)
settings.load_profile("kinemesh")

from tests._e2e_session import e2e_session as e2e_session  # noqa: E402  (the shared simulated session)
