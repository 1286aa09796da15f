# A Zenoh router, the tracking server, a simulated scanner, a live table and the OpenIGTLink bridge for 3D Slicer,
# on one Docker network.
#   docker compose -f docker/compose.yaml up --build
# The server joins the router (it does not embed one here), so more servers and clients, on other hosts
# too, can join the same router; scanner namespaces are separated by --scanner.
services:
  zenohd:
    # Keep this tag at the eclipse-zenoh version pip installs in the image (1.x routers and clients interoperate,
    # but matching versions is what Zenoh tests).
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    # Published on the loopback only: other hosts join through a router of their own network, not this port.
    ports: ["127.0.0.1:7447:7447"]

  server:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: smarttrack
    command: ["smart-server", "--config", "spheres", "--scanner", "scanner0",
              "--mode", "peer", "--connect", "tcp/zenohd:7447", "--connect-timeout-s", "30",
              "--metrics-port", "9464", "--metrics-host", "0.0.0.0"]
    volumes: ["templates:/opt/smarttrack/out"]
    # Prometheus metrics (http://127.0.0.1:9464/metrics): all interfaces inside the container, this host only outside.
    ports: ["127.0.0.1:9464:9464"]
    depends_on: [zenohd]

  stream:
    image: smarttrack
    command: ["smart-client", "stream", "--scenario", "spheres-linear", "--frames", "300", "--loop",
              "--scanner", "scanner0", "--streams-dir", "out/streams", "--wait-server-s", "120",
              "--wait-configured-s", "300", "--connect", "tcp/zenohd:7447", "--connect-timeout-s", "30"]
    volumes: ["templates:/opt/smarttrack/out"]
    depends_on: [server]

  watch:
    image: smarttrack
    command: ["smart-client", "watch", "--scanner", "scanner0", "--connect", "tcp/zenohd:7447",
              "--connect-timeout-s", "30"]
    depends_on: [zenohd]
    tty: true

  igtl:
    # OpenIGTLink for 3D Slicer: it listens on every interface of its container, published on this machine's
    # loopback only (Slicer on this machine connects to localhost:18944).
    image: smarttrack
    command: ["smart-client", "igtl", "--host", "0.0.0.0", "--port", "18944", "--scanner", "scanner0",
              "--connect", "tcp/zenohd:7447", "--connect-timeout-s", "30"]
    ports: ["127.0.0.1:18944:18944"]
    depends_on: [zenohd]

volumes:
  templates:
