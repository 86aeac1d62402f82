# The OrbitGrasp service with Docker Compose, from the checkout's root:
#   docker compose -f docker/compose.yaml up --build             # CPU
#   docker compose -f docker/compose.yaml --profile cuda up --build orbitgrasp-cuda
# Ports are published on the host's loopback only; set ORBITGRASP_TOKEN (e.g. in an .env
# file next to this one) before publishing them anywhere else.
x-service: &service
  restart: unless-stopped
  environment:
    ORBITGRASP_TOKEN: ${ORBITGRASP_TOKEN:-}
    ORBITGRASP_LOG_FORMAT: json
    ORBITGRASP_QUEUE_SIZE: "32"
    XDG_CACHE_HOME: /tmp/cache  # the root file system is read-only
  read_only: true
  tmpfs:
    - /tmp
  security_opt:
    - no-new-privileges:true
  stop_grace_period: 40s

services:
  orbitgrasp:
    <<: *service
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    image: orbitgrasp:cpu
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:50051:50051"

  orbitgrasp-cuda:
    <<: *service
    profiles: ["cuda"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: orbitgrasp:cuda
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:50051:50051"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
