"""Size limits of protocol v1, so that a hostile or broken message cannot allocate gigabytes.

Each is generous for real MR acquisitions (a 7 T 64-channel scanner fits) and small next to memory.
"""

MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
MAX_STRING_CHARS = 4096
MAX_LIST_ITEMS = 65536
MAX_CHANNELS = 128
MAX_SAMPLES = 16384
MAX_MATRIX = 2048
MAX_PROFILES = 65536
MAX_ECHOES = 32
MAX_PLANES = 8
MAX_DEVICES = 256
MAX_IMAGE_PIXELS = 4096 * 4096
MAX_MAP_ITEMS = 1024
MAX_NESTING = 8
# A line's traj may reach beyond the sampled [-0.5, 0.5) (an off-centre echo, a gradient-delay correction);
# samples past the recon matrix's Nyquist get no weight, and a |k| above this is not a radial readout.
MAX_TRAJ_K = 1.0
