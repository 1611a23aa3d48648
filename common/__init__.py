"""Vocabulary both sides share: messages, configuration, units and frames, the SHER model."""
