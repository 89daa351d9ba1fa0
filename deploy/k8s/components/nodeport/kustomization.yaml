# Expose the edges on fixed node ports instead of a load balancer (clusters without one; a UPF that routes
# the UE pool to the nodes): edge and edge-a on node port 30700, edge-b on 30701 (in 30000-32767).
# Used by overlays/single-nodeport and overlays/pair-nodeport; add it to your own overlay with
#   components: [../../components/nodeport]
#
# externalTrafficPolicy stays Local (the UAV's source address is kept for the affinity and the NetworkPolicy),
# so a node port answers only on a node that runs that edge's pod: point a UAV at those nodes
# (`kubectl -n uavedge get pods -o wide`), or pin each edge to known nodes with a nodeSelector in your overlay.
# The NetworkPolicy is unchanged: it filters on the pod's port (7000), not the node port.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - target:
      kind: Service
      name: edge
    patch: |-
      - {op: replace, path: /spec/type, value: NodePort}
      - {op: add, path: /spec/ports/0/nodePort, value: 30700}
  - target:
      kind: Service
      name: edge-a
    patch: |-
      - {op: replace, path: /spec/type, value: NodePort}
      - {op: add, path: /spec/ports/0/nodePort, value: 30700}
  - target:
      kind: Service
      name: edge-b
    patch: |-
      - {op: replace, path: /spec/type, value: NodePort}
      - {op: add, path: /spec/ports/0/nodePort, value: 30701}
