"""Kinemesh core: numbers in, numbers out (no servers, sockets or environment variables).

Modules are named after domain nouns: ``transforms``, ``body_model``, ``recording``, ``simulation``,
``calibration``, ``fitting``, ``tracking``, ``deformation``, ``resampling``, ``evaluation``, ``export``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kinemesh")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"
