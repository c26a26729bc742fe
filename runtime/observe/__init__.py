"""Observers of a run: the live view, record, run log, taps and the scene they draw."""
