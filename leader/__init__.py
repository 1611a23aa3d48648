"""The Omni side: input devices, clutch and engage, motion scaling and registration, haptic
rendering of the returned sclera force, and the leader node. Never imports ``follower``
or ``sim``: devices are handed in by ``sher_teleop``."""
