# Every edge pod admits exactly one kind of traffic: UDP to port 7000 (the container port) from the UAVs'
# addresses. Nothing else reaches it (no other port, no TCP, no other pod of the cluster), and it opens no
# connection of its own; replies to the admitted datagrams pass (NetworkPolicy is stateful).
#
# Set the CIDR to the source addresses the edge sees for UAV traffic (externalTrafficPolicy: Local keeps them):
#   - the UE address pool of the 5G core when the UPF routes it to this cluster (10.45.0.0/16 below is
#     Open5GS's default pool, an example only), or
#   - the UPF's N6 address (as /32) when the UPF NATs the UEs, or the load balancer's own addresses when it
#     proxies instead of passing the client address through.
# In an overlay:
#   patches:
#     - target: {kind: NetworkPolicy, name: edges-from-uavs}
#       patch: |-
#         - {op: replace, path: /spec/ingress/0/from/0/ipBlock/cidr, value: 100.64.0.0/10}
# The probes need no rule: they run inside the pod and talk to 127.0.0.1.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: edges-from-uavs
  labels:
    app.kubernetes.io/name: uavedge
    app.kubernetes.io/part-of: uavedge
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: uavedge
      app.kubernetes.io/component: edge
  policyTypes:
    - Ingress
    - Egress
  ingress:
    - from:
        - ipBlock:
            cidr: 10.45.0.0/16
      ports:
        - protocol: UDP
          port: 7000
  # No egress rule: the edge initiates nothing (no DNS, no API server).
  egress: []
