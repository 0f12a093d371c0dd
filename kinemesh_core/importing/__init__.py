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
        devices = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in BAG_SUFFIXES + MKV_SUFFIXES)
        if not devices:
            return write_folder_session(read_folder(src, session_id=_session_id(out_p)), out_p, workers=workers,
                                        progress=progress)  # fmt: skip
        return _import_staged(src, devices, out_p, workers=workers, progress=progress)
    if not src.exists():
        raise ImportFailure(str(src), "no such file or folder")
    if src.suffix.lower() in BAG_SUFFIXES + MKV_SUFFIXES:
        return _import_staged(None, [src], out_p, workers=workers, progress=progress)
    raise ImportFailure(
        str(src), "unknown source: give a folder with rig.yaml, a RealSense .bag/.db3 or an Azure Kinect/Orbbec .mkv"
    )


def _import_staged(
    root: Path | None, devices: list[Path], out: Path, *, workers: int, progress: Callable[[int], None] | None
) -> ImportResult:
    """Unpack device recordings into a staging folder beside ``out`` (camera folders of ``root`` linked in), then
    import that folder. A single device file with no ``root`` becomes one camera named after the file, on its own
    clock (``shared``), in one take spanning the recording."""
    import os
    import shutil
    import tempfile

    import yaml

    from kinemesh_core.importing._devices import unpack_k4a, unpack_realsense

    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.unpacking-", dir=out.parent))
    try:
        spans = []
        for dev in devices:
            cam = _session_id(Path(dev.stem))
            unpack = unpack_realsense if dev.suffix.lower() in BAG_SUFFIXES else unpack_k4a
            spans.append(unpack(dev, stage / cam))
        if root is not None:
            for p in root.iterdir():
                if p.is_dir() and not (stage / p.name).exists():
                    os.symlink(p.resolve(), stage / p.name, target_is_directory=True)
            shutil.copyfile(root / "rig.yaml", stage / "rig.yaml") if (root / "rig.yaml").is_file() else None
        else:
            t0, t1 = spans[0]
            rig = {"clock": {"kind": "shared"},
                   "captures": [{"name": "take-001", "kind": "take", "start_s": (t0 // 1000) / 1e6,
                                 "end_s": (t1 // 1000 + 1000) / 1e6}]}  # fmt: skip
            (stage / "rig.yaml").write_text(yaml.safe_dump(rig))
        rec = read_folder(stage, session_id=_session_id(out))
        label = str(root if root is not None else devices[0])
        return write_folder_session(rec, out, workers=workers, progress=progress, source=label)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _session_id(out: Path) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9._-]", "-", out.resolve().name).strip("-._")[:64] or "imported"
