# The redundant pair: two independent edges, edge-a and edge-b, each a Deployment with its own UDP Service
# (two load balancer addresses), never on the same node. A UAV lists both:
#   uavedge uav fly --edge EDGE_A_IP:7000 --edge EDGE_B_IP:7000 --key-file uav.key
#   EDGE_A_IP: kubectl -n uavedge get service edge-a -o jsonpath='{.status.loadBalancer.ingress[0].ip}'
# Each edge is sized to carry the whole fleet alone. The NetworkPolicy and the PodDisruptionBudget select both
# (minAvailable: 1: a drain takes one edge at a time).
#
#   kubectl apply -k deploy/k8s/overlays/pair
#
# Needs two schedulable nodes with 2 CPU and 384Mi free each (plus room for one more pod during a rollout).
# On a one-node cluster (kind's default) edge-b stays Pending: use the single overlay or a two-worker cluster.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: uavedge
resources:
  - ../../base/namespace
  - ../../base/policy
  - edge-a
  - edge-b
# Patched here, after edge-a/ and edge-b/ set their instance labels (a labels transformer would also rewrite
# matchLabels in an affinity term; matchExpressions are left alone). Required anti-affinity by host: an edge
# is never scheduled onto the node running the other one (also not its new pod during a rollout); preferred
# anti-affinity by zone spreads them further where the nodes carry zone labels.
patches:
  - target:
      kind: Deployment
      name: edge-a
    patch: |-
      - op: add
        path: /spec/template/spec/affinity
        value:
          podAntiAffinity:
            requiredDuringSchedulingIgnoredDuringExecution:
              - topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchExpressions:
                    - {key: app.kubernetes.io/instance, operator: In, values: [edge-b]}
            preferredDuringSchedulingIgnoredDuringExecution:
              - weight: 100
                podAffinityTerm:
                  topologyKey: topology.kubernetes.io/zone
                  labelSelector:
                    matchExpressions:
                      - {key: app.kubernetes.io/instance, operator: In, values: [edge-b]}
  - target:
      kind: Deployment
      name: edge-b
    patch: |-
      - op: add
        path: /spec/template/spec/affinity
        value:
          podAntiAffinity:
            requiredDuringSchedulingIgnoredDuringExecution:
              - topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchExpressions:
                    - {key: app.kubernetes.io/instance, operator: In, values: [edge-a]}
            preferredDuringSchedulingIgnoredDuringExecution:
              - weight: 100
                podAffinityTerm:
                  topologyKey: topology.kubernetes.io/zone
                  labelSelector:
                    matchExpressions:
                      - {key: app.kubernetes.io/instance, operator: In, values: [edge-a]}
