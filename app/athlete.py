"""The athlete's body mass for a session: ``SESSION/athlete.json``, written by the studio, read by the exports.

The studio keeps the athlete's mass in the profile and writes it into each of the athlete's session folders
(:func:`write_athlete_file`), as it writes the kept body shape into ``athlete_shape.json``. ``kinemesh export``
and the studio's export job then scale the segment masses to it (:func:`resolve_mass`) unless ``--mass-kg`` is
given; without either, the masses are the mesh's volume × the segment densities (``docs/biomechanics.md``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

#: The session file holding the athlete's body mass (``{"mass_kg": 72.5, "source": "athlete 3"}``).
ATHLETE_FILE = "athlete.json"

#: The body masses the profile accepts (kg): a person, not a typo of grams or pounds.
MASS_MIN_KG = 20.0
MASS_MAX_KG = 250.0

#: Where the segment masses' total came from (``mass_source`` in ``kinemesh export --json``).
FROM_OPTION = "--mass-kg"
FROM_PROFILE = "athlete profile"
FROM_DENSITIES = "mesh volume × densities"

#: The export formats whose output holds segment masses.
MASS_FORMATS = ("osim", "csv", "json", "report")


class AthleteFileError(ValueError):
    """``SESSION/athlete.json`` exists but cannot be used; the message says what to do."""


def write_athlete_file(session_dir: str | Path, athlete_id: int, mass_kg: float | None) -> Path | None:
    """Write the athlete's mass into the session folder; with no mass, remove a file written earlier (the
    profile's mass was cleared). Returns the file written, or None."""
    path = Path(session_dir) / ATHLETE_FILE
    if mass_kg is None:
        path.unlink(missing_ok=True)
        return None
    doc = {"mass_kg": float(mass_kg), "source": f"athlete {athlete_id}"}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    tmp.replace(path)  # a reader never sees half a file
    return path


def read_athlete_mass(session_dir: str | Path) -> float | None:
    """The athlete's mass from ``SESSION/athlete.json``; None when the file is absent or holds no mass.
    :class:`AthleteFileError` for a file that is not JSON or a mass outside the profile's range."""
    path = Path(session_dir) / ATHLETE_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AthleteFileError(f"{path} cannot be read ({exc}): fix or delete it, or give --mass-kg") from None
    mass = doc.get("mass_kg") if isinstance(doc, dict) else None
    if mass is None:
        return None
    if not isinstance(mass, int | float) or isinstance(mass, bool) or not math.isfinite(mass):
        raise AthleteFileError(f"{path}: mass_kg must be a number of kilograms, got {mass!r}")
    if not MASS_MIN_KG <= mass <= MASS_MAX_KG:
        raise AthleteFileError(
            f"{path}: mass_kg {mass:g} is outside {MASS_MIN_KG:g}-{MASS_MAX_KG:g} kg: fix it, or give --mass-kg"
        )
    return float(mass)


def resolve_mass(session_dir: str | Path, mass_kg: float | None) -> tuple[float | None, str]:
    """(the body mass for the segments, where it came from): ``mass_kg`` when given, else the session's
    ``athlete.json``, else None (the mesh's volume × densities)."""
    if mass_kg is not None:
        return float(mass_kg), FROM_OPTION
    profile = read_athlete_mass(session_dir)
    if profile is not None:
        return profile, FROM_PROFILE
    return None, FROM_DENSITIES
