# One edge: Deployment and UDP Service "edge" (type LoadBalancer), the NetworkPolicy and the PDB, in
# namespace uavedge. UAVs fly with `uavedge uav fly --edge EDGE_IP:7000 --key-file uav.key`, EDGE_IP from
#   kubectl -n uavedge get service edge -o jsonpath='{.status.loadBalancer.ingress[0].ip}'
#
#   kubectl apply -k deploy/k8s/overlays/single
#
# Site settings belong here (a copy of this overlay), e.g. the UAVs' CIDR (see base/policy/networkpolicy.yaml)
# or an image from a registry:
#   images:
#     - {name: uavedge-edge, newName: registry.local/uavedge-edge, newTag: 0.1.0}
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
