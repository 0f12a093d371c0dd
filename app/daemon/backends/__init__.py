"""Sensor backends behind one interface (:class:`SensorBackend`); drivers are imported only when opened."""

from app.daemon.backends.base import BackendUnavailable as BackendUnavailable
from app.daemon.backends.base import RawFrame as RawFrame
from app.daemon.backends.base import SensorBackend as SensorBackend

__all__ = ["BackendUnavailable", "RawFrame", "SensorBackend"]
