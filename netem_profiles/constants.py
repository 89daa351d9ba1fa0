"""The link's facts that every part of netem_profiles shares, defined once: its two directions and the size of
the modelled bulk packets (the UAV's own bulk uplink traffic, as the tc sidecar really sends it)."""

from __future__ import annotations

DIRECTIONS = ("uplink", "downlink")
BULK_PACKET_BYTES = 1400  # on the wire (IP + UDP headers included): what the engines model, what tc.py sends
