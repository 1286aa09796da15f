"""smarttrack.server."""
