"""The processing pipeline's domain error."""

from __future__ import annotations


class ProcessingError(Exception):
    """A take cannot be processed for a reason the user can act on (the message says what happened and what to
    do): no calibrated sensor, no init capture, a failed initialization, a take with no usable frame."""
