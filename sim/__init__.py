"""The simulated world, the embedded default for every device: robot, eye phantom, FBG tool,
handle force sensor (and, with the study, the surgeon and the Omni)."""
