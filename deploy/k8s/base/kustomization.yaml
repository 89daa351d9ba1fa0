# The kustomize base: one edge (Deployment + UDP Service "edge") in namespace uavedge, with the policy objects
# every edge of the namespace shares (NetworkPolicy, PodDisruptionBudget). Deploy an overlay, not the base:
#
#   kubectl apply -k deploy/k8s/overlays/single     # one edge
#   kubectl apply -k deploy/k8s/overlays/pair       # edge-a and edge-b on different nodes
#
# See deploy/k8s/README.md (the key Secret must exist first).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: uavedge
resources:
  - namespace
  - edge
  - policy
