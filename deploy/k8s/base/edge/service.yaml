# The UAVs' way in: UDP port 7000 of the edge pods. UAVs are outside the cluster (5G UEs, their traffic leaves
# the core network's UPF towards this cluster), so the Service is exposed: type LoadBalancer here (an address
# per edge from the cluster's load balancer: MetalLB, a cloud NLB, ...); the nodeport component
# (deploy/k8s/components/nodeport, overlays single-nodeport and pair-nodeport) exposes a fixed node port instead.
apiVersion: v1
kind: Service
metadata:
  name: edge
  labels:
    app.kubernetes.io/name: uavedge
    app.kubernetes.io/component: edge
    app.kubernetes.io/part-of: uavedge
spec:
  type: LoadBalancer
  # Local keeps the UAV's own source address: traffic is not SNATed to a node's address on its way to the pod.
  # sessionAffinity keys on that address (with Cluster every UAV entering through one node would look like one
  # client), the NetworkPolicy admits the UAVs by it, and the edge's logs show it. The price: only nodes that
  # run an edge pod take traffic (a load balancer learns which from the health check node port).
  externalTrafficPolicy: Local
  # Each UAV's session (warm start, estimator, mission) lives in one edge process: keep a UAV on the same pod
  # while there is more than one behind this Service, also across a blackout longer than the conntrack timeout
  # or a UAV restart that changes its source port. 1800 s outlasts a battery's flight; the range is 1..86400.
  sessionAffinity: ClientIP
  sessionAffinityConfig:
    clientIP:
      timeoutSeconds: 1800
  selector:
    app.kubernetes.io/name: uavedge
    app.kubernetes.io/component: edge
  ports:
    - name: uav-udp
      protocol: UDP
      port: 7000
      targetPort: uav-udp
