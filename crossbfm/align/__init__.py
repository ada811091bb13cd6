"""Canonical frames, per-robot distributions and the phase scan (the align stage's library)."""
