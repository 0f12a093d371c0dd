"""Bring recordings of a real rig in as ordinary session folders (``kinemesh import``; ``docs/import.md``).

Sources: the generic multi-camera folder (``rig.yaml``, per camera ``intrinsics.json`` and ``depth/<t_ns>.png``),
an Intel RealSense recording (``.bag`` / ``.db3``, through pyrealsense2's playback) and an Azure Kinect / Orbbec
``.mkv`` (through pyk4a's playback, where the K4A SDK is installed). :func:`import_source` picks the reader from the
source and writes the session all or nothing; bad input raises :class:`ImportFailure`, one line naming the file
and field.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from kinemesh_core.importing._errors import ImportFailure as ImportFailure
from kinemesh_core.importing._folder import CameraSource as CameraSource
from kinemesh_core.importing._folder import CaptureSpec as CaptureSpec
from kinemesh_core.importing._folder import FolderRecording as FolderRecording
from kinemesh_core.importing._folder import read_folder as read_folder
from kinemesh_core.importing._write import ImportedCapture as ImportedCapture
from kinemesh_core.importing._write import ImportResult as ImportResult
from kinemesh_core.importing._write import depth_to_mm as depth_to_mm
from kinemesh_core.importing._write import write_folder_session as write_folder_session

BAG_SUFFIXES = (".bag", ".db3")
MKV_SUFFIXES = (".mkv",)

__all__ = [
    "BAG_SUFFIXES",
    "MKV_SUFFIXES",
    "CameraSource",
    "CaptureSpec",
    "FolderRecording",
    "ImportFailure",
    "ImportResult",
    "ImportedCapture",
    "depth_to_mm",
    "import_source",
    "read_folder",
    "write_folder_session",
]


def import_source(
    source: str | Path,
    out: str | Path,
    *,
    workers: int = 2,
    progress: Callable[[int], None] | None = None,
) -> ImportResult:
    """Import ``source`` (a folder with ``rig.yaml``, a RealSense ``.bag``/``.db3`` or a K4A ``.mkv``) as the new
    session folder ``out``. Raises :class:`ImportFailure`; nothing is left at ``out`` when it does."""
    src = Path(source)
    out_p = Path(out)
    if out_p.exists() and (not out_p.is_dir() or any(out_p.iterdir())):
        raise ImportFailure(str(out_p), "--out: already exists and is not empty; choose a new session folder")
    if src.is_dir():
        return write_folder_session(read_folder(src, session_id=_session_id(out_p)), out_p, workers=workers,
                                    progress=progress)  # fmt: skip
    if not src.exists():
        raise ImportFailure(str(src), "no such file or folder")
    suffix = src.suffix.lower()
    if suffix in BAG_SUFFIXES:
        from kinemesh_core.importing._bag import import_bag

        return import_bag(src, out_p, session_id=_session_id(out_p), progress=progress)
    if suffix in MKV_SUFFIXES:
        from kinemesh_core.importing._mkv import import_mkv

        return import_mkv(src, out_p, session_id=_session_id(out_p), progress=progress)
    raise ImportFailure(
        str(src), "unknown source: give a folder with rig.yaml, a RealSense .bag/.db3 or an Azure Kinect/Orbbec .mkv"
    )


def _session_id(out: Path) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._-]", "-", out.resolve().name).strip("-._")[:64] or "imported"
