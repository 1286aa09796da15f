"""smarttrack.protocol."""
