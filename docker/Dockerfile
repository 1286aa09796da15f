# smarttrack: one image for smart-server and smart-client (stream, watch, record, soak).
#   docker build -f docker/Dockerfile -t smarttrack .        (from the repository root; podman build alike)
#
# Build stage: the wheel of this checkout (the chains ride along as package data of smarttrack.configs).
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY forward forward
COPY simulation simulation
COPY pipelines pipelines
COPY transport transport
COPY server server
COPY client client
COPY configs configs
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

# Runtime stage: the wheel and its dependencies only, no sources and no build tools.
FROM python:3.11-slim
# OpenMP runtime for finufft's wheels; ffmpeg so `smart-client record` writes MP4 instead of GIF; tini as
# PID 1, so SIGTERM from `docker stop` reaches the server's handlers and exited children are reaped.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 ffmpeg tini \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /wheels /wheels
# eclipse-zenoh pinned to the zenohd image in compose.yaml.
RUN pip install --no-cache-dir /wheels/*.whl "eclipse-zenoh==1.10.2" && rm -rf /wheels

RUN useradd --create-home --uid 1000 smart && mkdir -p /opt/smarttrack/out && chown smart /opt/smarttrack/out
USER smart
WORKDIR /opt/smarttrack
# Templates, density weights and simulated streams are cached in the volume, so a restart reuses them.
ENV OMP_WAIT_POLICY=PASSIVE \
    SMARTTRACK_CACHE_DIR=/opt/smarttrack/out/cache
VOLUME ["/opt/smarttrack/out"]
EXPOSE 7447
ENTRYPOINT ["tini", "--"]
CMD ["smart-server", "--config", "spheres", "--listen", "tcp/0.0.0.0:7447"]
