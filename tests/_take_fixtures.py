"""A processed take written without running the pipeline (synthetic body model), for export/job tests."""

from __future__ import annotations

from pathlib import Path

from tests._viewer_fixtures import write_take


def make_processed_take(session_dir: Path, *, n_frames: int = 8, take: str = "take-001", seed: int = 0) -> Path:
    """Write ``session.json`` (a stand-in) and ``results/<take>/`` of a synthetic-model motion at 60 Hz."""
    session_dir.mkdir(parents=True, exist_ok=True)
    (session_dir / "session.json").write_text("{}")
    write_take(session_dir, take, n_frames, rate_hz=60.0, seed=seed)
    return session_dir
