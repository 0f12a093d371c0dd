"""Simulated studio: scenarios, virtual sensors, motions, whole-session simulation and ground truth.

See ``docs/simulation.md``. The public names below are re-exported lazily (PEP 562), so importing one light
submodule (``kinemesh_core.simulation.scenario``, as the sensor daemon does) does not pull in the renderer,
the motion library or scipy.

* scenarios: :func:`load_scenario`, :func:`parse_scenario`, :class:`Scenario`, :class:`ScenarioError`
* sessions: :func:`simulate_session`, :class:`SimulationSummary`, :func:`build_rig`, :class:`Rig`,
  :func:`rig_coverage`, :func:`plan_captures`, :class:`SimBody`
* clocks: :class:`SensorClock`, :func:`frame_schedule`, :func:`simulate_exchanges`
* truth: :func:`read_truth`, :class:`Truth`, :class:`CaptureTruth`
* sensors and rendering: :func:`make_sensor`, :class:`SensorModel`, :class:`FrameRenderer`, :class:`RenderPool`,
  :class:`StaticScene`
* bodies and motion: :func:`make_motion`, :data:`MOTIONS`, :class:`ClothingSpec`, :func:`clothing_offsets`,
  :class:`BvhMotion`, :func:`mhad_marker_set`, :func:`marker_positions`
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS: dict[str, str] = {
    # scenario
    "Scenario": "scenario",
    "ScenarioError": "scenario",
    "load_scenario": "scenario",
    "parse_scenario": "scenario",
    # session
    "Rig": "session",
    "RigSensor": "session",
    "SimBody": "session",
    "SimulationSummary": "session",
    "build_rig": "session",
    "plan_captures": "session",
    "rig_coverage": "session",
    "simulate_session": "session",
    # clocks
    "SensorClock": "clocks",
    "frame_schedule": "clocks",
    "simulate_exchanges": "clocks",
    # truth
    "CaptureTruth": "truth",
    "Truth": "truth",
    "read_truth": "truth",
    # sensors and rendering
    "SensorModel": "sensor",
    "make_sensor": "sensor",
    "FrameRenderer": "render",
    "RenderPool": "render",
    "StaticScene": "render",
    # bodies and motion
    "MOTIONS": "motion",
    "make_motion": "motion",
    "ClothingSpec": "subject",
    "clothing_offsets": "subject",
    "BvhMotion": "bvh",
    "marker_positions": "markers",
    "mhad_marker_set": "markers",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from kinemesh_core.simulation.bvh import BvhMotion as BvhMotion
    from kinemesh_core.simulation.clocks import SensorClock as SensorClock
    from kinemesh_core.simulation.clocks import frame_schedule as frame_schedule
    from kinemesh_core.simulation.clocks import simulate_exchanges as simulate_exchanges
    from kinemesh_core.simulation.markers import marker_positions as marker_positions
    from kinemesh_core.simulation.markers import mhad_marker_set as mhad_marker_set
    from kinemesh_core.simulation.motion import MOTIONS as MOTIONS
    from kinemesh_core.simulation.motion import make_motion as make_motion
    from kinemesh_core.simulation.render import FrameRenderer as FrameRenderer
    from kinemesh_core.simulation.render import RenderPool as RenderPool
    from kinemesh_core.simulation.render import StaticScene as StaticScene
    from kinemesh_core.simulation.scenario import Scenario as Scenario
    from kinemesh_core.simulation.scenario import ScenarioError as ScenarioError
    from kinemesh_core.simulation.scenario import load_scenario as load_scenario
    from kinemesh_core.simulation.scenario import parse_scenario as parse_scenario
    from kinemesh_core.simulation.sensor import SensorModel as SensorModel
    from kinemesh_core.simulation.sensor import make_sensor as make_sensor
    from kinemesh_core.simulation.session import Rig as Rig
    from kinemesh_core.simulation.session import RigSensor as RigSensor
    from kinemesh_core.simulation.session import SimBody as SimBody
    from kinemesh_core.simulation.session import SimulationSummary as SimulationSummary
    from kinemesh_core.simulation.session import build_rig as build_rig
    from kinemesh_core.simulation.session import plan_captures as plan_captures
    from kinemesh_core.simulation.session import rig_coverage as rig_coverage
    from kinemesh_core.simulation.session import simulate_session as simulate_session
    from kinemesh_core.simulation.subject import ClothingSpec as ClothingSpec
    from kinemesh_core.simulation.subject import clothing_offsets as clothing_offsets
    from kinemesh_core.simulation.truth import CaptureTruth as CaptureTruth
    from kinemesh_core.simulation.truth import Truth as Truth
    from kinemesh_core.simulation.truth import read_truth as read_truth


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'kinemesh_core.simulation' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"kinemesh_core.simulation.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
