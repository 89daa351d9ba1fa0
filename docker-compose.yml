# uavedge in docker compose: the edge service, one UAV, and the network impairment between them.
#
#   scripts/build-images                                   # once: images from docker/*.Dockerfile (works offline)
#   PROFILE=paper-latency docker compose up                # netem mode: tc sidecars (Linux host with sch_netem)
#   PROFILE=paper-latency docker compose -f docker-compose.yml -f docker/compose.relay.yml up   # relay mode
#   docker compose down -v                                 # remove the containers and the key volume
#
# The run's outputs land in ./runs/$RUN/ (default RUN=compose-$PROFILE): telemetry.csv, summary.json and
# each service's log with its stats line. Every service stops by itself when the flight is over.
# Settings (environment or a .env file): PROFILE (nominal), RUN, DURATION (default: the whole profile),
# POLICY (bridge), PLANT (realistic | ideal, as `scenario run --plant`), FALLBACK (the agent's default for the policy), MISSION (circle), SEED (1), START_DELAY (5 s before mission t=0),
# EDGE_ARGS (extra `uavedge edge serve` flags), UAVEDGE_RUNS (./runs), UAVEDGE_IMAGE_PREFIX (uavedge),
# UAVEDGE_TAG (latest), UAVEDGE_BASE (base image for `docker compose build`), UAVEDGE_EDGE_PORT (7000), UAVEDGE_RELAY_PORT (7001), UAVEDGE_KPI_PORT (7100).

x-uav-image: &uav-image
  image: ${UAVEDGE_IMAGE_PREFIX:-uavedge}-uav:${UAVEDGE_TAG:-latest}
  build: &uav-build
    context: .
    dockerfile: docker/uav.Dockerfile
    args: &build-args
      # `docker compose build` also installs from ./wheelhouse only (fill it with scripts/build-images).
      BASE: ${UAVEDGE_BASE:-python:3.11-slim}
      PIP_NO_INDEX: "1"

x-run-env: &run-env
  PROFILE: ${PROFILE:-nominal}
  RUN: ${RUN:-}
  SEED: ${SEED:-1}
  KPI_PORT: ${UAVEDGE_KPI_PORT:-7100}
  STOP_AFTER_FLIGHT: "1"

x-run-volumes: &run-volumes
  - shared:/shared
  - ${UAVEDGE_RUNS:-./runs}:/runs

x-alive: &alive
  interval: 5s
  timeout: 3s
  retries: 3

services:
  # One-shot: a fresh key for this run, into the shared volume, given to the services' user (uid 10001, the
  # images' USER) with mode 0400, and the shared volume and this run's folder handed to that user (and no
  # state left from an earlier run). The only service that runs as root, and it has no network; every other
  # runs as the images' user (the tc sidecars with NET_ADMIN, through tc's file capability).
  keygen:
    <<: *uav-image
    command: ["/opt/uavedge/docker/keygen.sh"]
    user: "0:0"
    network_mode: none
    environment: *run-env
    volumes: *run-volumes

  edge:
    image: ${UAVEDGE_IMAGE_PREFIX:-uavedge}-edge:${UAVEDGE_TAG:-latest}
    build:
      context: .
      dockerfile: docker/edge.Dockerfile
      args: *build-args
    command: ["/opt/uavedge/docker/edge-run.sh"]
    init: true
    environment:
      <<: *run-env
      EDGE_BIND: 0.0.0.0:${UAVEDGE_EDGE_PORT:-7000}
      EDGE_ARGS: ${EDGE_ARGS:-}
    volumes: *run-volumes
    depends_on:
      keygen:
        condition: service_completed_successfully
    healthcheck:
      # Ready when it answers an authenticated time_sync request on its UDP port.
      test: ["CMD", "python3", "/opt/uavedge/docker/healthcheck.py", "127.0.0.1:${UAVEDGE_EDGE_PORT:-7000}",
             "/shared/uav.key"]
      interval: 2s
      timeout: 3s
      retries: 60
    stop_grace_period: 15s

  uav:
    <<: *uav-image
    command: ["/opt/uavedge/docker/uav-run.sh"]
    init: true
    environment:
      <<: *run-env
      EDGE_ADDR: edge:${UAVEDGE_EDGE_PORT:-7000}
      DURATION: ${DURATION:-}
      POLICY: ${POLICY:-bridge}
      PLANT: ${PLANT:-realistic}
      FALLBACK: ${FALLBACK:-}
      MISSION: ${MISSION:-circle}
      START_DELAY: ${START_DELAY:-5}
    volumes: *run-volumes
    depends_on:
      edge:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "test", "-e", "/shared/running/uav"]
      <<: *alive
    stop_grace_period: 15s

  # netem mode: tc sidecars. The uplink one shares the UAV's network namespace (its egress is the uplink) and
  # also publishes the SINR feed to the agent's KPI port and the profile's bulk uplink traffic; the downlink
  # one shares the edge's. Both exit with a message naming the relay mode where the kernel has no sch_netem.
  netem-uav:
    <<: *uav-image
    command: ["/opt/uavedge/docker/netem-sidecar.sh", "uplink"]
    init: true
    network_mode: "service:uav"
    cap_add: [NET_ADMIN]
    environment:
      <<: *run-env
      NETEM_DEV: eth0
      BULK_TO: edge:9
    volumes: *run-volumes
    depends_on:
      uav:
        condition: service_started
    healthcheck:
      test: ["CMD", "test", "-e", "/shared/running/netem-uplink"]
      <<: *alive
    stop_grace_period: 15s

  netem-edge:
    <<: *uav-image
    command: ["/opt/uavedge/docker/netem-sidecar.sh", "downlink"]
    init: true
    network_mode: "service:edge"
    cap_add: [NET_ADMIN]
    environment:
      <<: *run-env
      NETEM_DEV: eth0
    volumes: *run-volumes
    depends_on:
      edge:
        condition: service_healthy
      uav:
        condition: service_started
    healthcheck:
      test: ["CMD", "test", "-e", "/shared/running/netem-downlink"]
      <<: *alive
    stop_grace_period: 15s

volumes:
  shared:
