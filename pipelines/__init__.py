"""smarttrack.pipelines."""
