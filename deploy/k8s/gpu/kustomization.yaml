# The base with the learner on one NVIDIA GPU: an image built with the `cuda` feature
# (escape:cuda; docs/DISTRIBUTED.md) and a GPU request. `kubectl apply -k deploy/k8s/gpu`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - path: learner-gpu.yaml
