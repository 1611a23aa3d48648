"""The Omni side: input devices, clutch and engage, motion scaling, haptic rendering.

Built by the distributed teleoperation issue; nothing here yet.
"""
