# The redundant pair on node ports: edge-a on 30700, edge-b on 30701 (UDP):
#   kubectl apply -k deploy/k8s/overlays/pair-nodeport
#   uavedge uav fly --edge NODE_A:30700 --edge NODE_B:30701 ...   (the nodes running edge-a and edge-b)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../pair
components:
  - ../../components/nodeport
