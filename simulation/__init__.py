"""smarttrack.simulation."""
