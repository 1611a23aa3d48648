"""Everything that carries samples: the Zenoh session and its QoS, the receivers that keep
only the newest sample, and (with the monitoring issue) the rerun monitor and the recorder."""
