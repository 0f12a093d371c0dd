"""Simulated studio: scenarios, virtual sensors, motions, whole-session simulation and ground truth.

Public entry points (see ``docs/simulation.md``): :func:`load_scenario` / :class:`Scenario`
(``scenario``), :func:`simulate_session` (``session``), :func:`read_truth` (``truth``) and the
sensor clock model (``clocks``).
"""
