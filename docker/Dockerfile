# smarttrack: one image for smart-server and smart-client (stream, watch, record, soak).
#   docker build -f docker/Dockerfile -t smarttrack .
FROM python:3.11-slim

# OpenMP runtime for finufft's wheels; ffmpeg so `smart-client record` writes MP4 instead of GIF.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 ffmpeg \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/smarttrack
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY forward forward
COPY simulation simulation
COPY pipelines pipelines
COPY transport transport
COPY server server
COPY client client
COPY configs configs
# eclipse-zenoh pinned to the zenohd image in compose.yaml.
RUN pip install --no-cache-dir . "eclipse-zenoh==1.10.2"

# Templates are simulated on first use of a header and cached here; mount a volume to keep them.
ENV OMP_WAIT_POLICY=PASSIVE
VOLUME ["/opt/smarttrack/out"]
EXPOSE 7447
CMD ["smart-server", "--config", "configs/spheres.toml", "--listen", "tcp/0.0.0.0:7447"]
