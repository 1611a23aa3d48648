"""The comparative study runner and the statistics of the paper's Tables I and II.

Built by the study issue; nothing here yet.
"""
