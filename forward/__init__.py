"""smarttrack.forward: the forward model of a device in the SMART sequence (devices, field shift, FORECAST,
templates). A reconstruction input, used by ``pipelines`` (templates) and ``simulation`` (streams)."""
