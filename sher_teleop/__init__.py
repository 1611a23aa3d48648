"""sher-teleop: Zenoh-based teleoperation of the Steady-Hand Eye Robot with adaptive sclera
force control. This package is the command line: the one place that picks backends
(simulated or real) and wires cores, devices and transport together."""

__version__ = "0.1.0"
