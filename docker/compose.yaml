# The OrbitGrasp service with Docker Compose, from the checkout's root:
#   docker compose -f docker/compose.yaml up --build                                    # CPU
#   docker compose -f docker/compose.yaml --profile cuda up --build orbitgrasp-cuda     # GPU
# The CPU service publishes 127.0.0.1:8000 (HTTP) and :50051 (gRPC); the GPU service, in the
# "cuda" profile, publishes 127.0.0.1:8001 and :50052, so the two never claim the same host port
# (`--profile cuda up` without a service name starts both).
#
# Ports are published on the host's loopback only; set ORBITGRASP_TOKEN (e.g. in docker/.env, next
# to this file) before publishing them anywhere else. Unset or empty, the service has no token.
#
# Beside a robot driver (e.g. the UR driver, whose control loop must not be starved), each service
# is held to ORBITGRASP_CPUS cores (default 2) and ORBITGRASP_TORCH_THREADS torch threads (default
# 2); set both in docker/.env to fit the machine.
#
# Custom weights: the root file system is read-only, so weights come in through the read-only
# volume /weights, the host folder ORBITGRASP_WEIGHTS_DIR (default docker/weights/). Put the
# .safetensors file there and uncomment ORBITGRASP_MODEL_PATH below with its name; left commented,
# the service loads the bundled default model.
x-service: &service
  restart: unless-stopped
  environment:
    ORBITGRASP_TOKEN: ${ORBITGRASP_TOKEN:-}
    ORBITGRASP_TORCH_THREADS: ${ORBITGRASP_TORCH_THREADS:-2}
    # a bundled model: default (Franka Panda), robotiq_2f85 (Robotiq 2F-85) or cpu_l3m2 (lmax 3, Panda);
    # ignored with MODEL_PATH
    ORBITGRASP_MODEL: ${ORBITGRASP_MODEL:-default}
    # ORBITGRASP_MODEL_PATH: /weights/model.safetensors
    # a fixed camera's crop for requests that send no workspace: "x0,y0,z0,x1,y1,z1" (metres); empty: none
    ORBITGRASP_WORKSPACE: ${ORBITGRASP_WORKSPACE:-}
    ORBITGRASP_LOG_FORMAT: json
    ORBITGRASP_QUEUE_SIZE: "32"
    XDG_CACHE_HOME: /tmp/cache  # the root file system is read-only
  cpus: ${ORBITGRASP_CPUS:-2}
  read_only: true
  tmpfs:
    - /tmp
  volumes:
    - ${ORBITGRASP_WEIGHTS_DIR:-./weights}:/weights:ro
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
      - "127.0.0.1:8001:8000"
      - "127.0.0.1:50052:50051"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
