# The single edge on node port 30700 (UDP) instead of a load balancer:
#   kubectl apply -k deploy/k8s/overlays/single-nodeport
#   uavedge uav fly --edge NODE_IP:30700 ...   (NODE_IP: the node running the edge pod, see the component)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../single
components:
  - ../../components/nodeport
