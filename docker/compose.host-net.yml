# Host networking, for the relay mode only: every service talks over the host's 127.0.0.1 and no bridge
# network carries any traffic (the compose test uses it, with dockerd started --bridge=none --iptables=false).
#
#   docker compose -f docker-compose.yml -f docker/compose.relay.yml -f docker/compose.host-net.yml up
#
# Pick free ports with UAVEDGE_EDGE_PORT, UAVEDGE_RELAY_PORT and UAVEDGE_KPI_PORT: they are the host's.
# The tc sidecars stay parked (profile "tc") and, if started anyway, get an empty network namespace:
# they must never put a qdisc on the host's own interfaces.
services:
  edge:
    network_mode: host
    environment:
      EDGE_BIND: 127.0.0.1:${UAVEDGE_EDGE_PORT:-7000}

  uav:
    network_mode: host

  relay:
    network_mode: host
    environment:
      EDGE_ADDR: 127.0.0.1:${UAVEDGE_EDGE_PORT:-7000}

  netem-uav:
    network_mode: none
    profiles: ["tc"]

  netem-edge:
    network_mode: none
    profiles: ["tc"]
