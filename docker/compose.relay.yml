# Relay mode: the userspace relay applies the profile between the UAV and the edge; works on any host (no
# sch_netem, no NET_ADMIN). Use it on top of the main file:
#
#   PROFILE=paper-sinr docker compose -f docker-compose.yml -f docker/compose.relay.yml up
#   (or COMPOSE_FILE=docker-compose.yml:docker/compose.relay.yml in the environment or in .env)
#
# The relay shares the UAV's network namespace (as the tc sidecar does), so the agent sends to the relay
# on 127.0.0.1 and the relay's SINR feed reaches the agent's KPI port on 127.0.0.1; the relay forwards to
# the edge. The tc sidecars are parked in the "tc" profile, so they do not start.
services:
  relay:
    image: ${UAVEDGE_IMAGE_PREFIX:-uavedge}-uav:${UAVEDGE_TAG:-latest}
    build:
      context: .
      dockerfile: docker/uav.Dockerfile
      args:
        BASE: ${UAVEDGE_BASE:-python:3.11-slim}
        PIP_NO_INDEX: "1"
    command: ["/opt/uavedge/docker/relay-run.sh"]
    init: true
    network_mode: "service:uav"
    environment:
      PROFILE: ${PROFILE:-nominal}
      RUN: ${RUN:-}
      SEED: ${SEED:-1}
      STOP_AFTER_FLIGHT: "1"
      RELAY_LISTEN: 127.0.0.1:${UAVEDGE_RELAY_PORT:-7001}
      EDGE_ADDR: edge:${UAVEDGE_EDGE_PORT:-7000}
      KPI_TO: 127.0.0.1:${UAVEDGE_KPI_PORT:-7100}
    volumes:
      - shared:/shared
      - ${UAVEDGE_RUNS:-./runs}:/runs
    depends_on:
      edge:
        condition: service_healthy
      uav:
        condition: service_started
    healthcheck:
      test: ["CMD", "test", "-e", "/shared/running/relay"]
      interval: 5s
      timeout: 3s
      retries: 3
    stop_grace_period: 15s

  uav:
    environment:
      EDGE_ADDR: 127.0.0.1:${UAVEDGE_RELAY_PORT:-7001}

  netem-uav:
    profiles: ["tc"]

  netem-edge:
    profiles: ["tc"]
