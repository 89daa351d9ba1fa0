# Voluntary disruptions (kubectl drain, node upgrades, cluster autoscaler) may take an edge pod only while
# another one stays available. With the pair (edge-a, edge-b, both selected here) one edge is drained at a
# time and the UAVs keep the other. With a single edge a drain waits: the edge is not evicted under flying
# UAVs; land the fleet, or apply the pair first, then drain (or delete this PDB knowingly).
# AlwaysAllow: a pod that is not ready (not answering its probe) never blocks a drain.
# Rollouts are not governed by this budget: the Deployment's maxUnavailable: 0 covers them.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: edges
  labels:
    app.kubernetes.io/name: uavedge
    app.kubernetes.io/part-of: uavedge
spec:
  minAvailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: uavedge
      app.kubernetes.io/component: edge
