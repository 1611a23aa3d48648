"""Everything that carries samples: Zenoh session, in-process link, monitor and recorder taps.

Built by the distributed teleoperation issue; nothing here yet.
"""
