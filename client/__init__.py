"""smarttrack.client."""
