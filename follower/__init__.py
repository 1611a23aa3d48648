"""The SHER side: control modes, adaptive sclera force control, the QP, the state machine.

Nothing here imports ``sim`` or ``leader``: backends are handed in by ``sher_teleop``.
"""
