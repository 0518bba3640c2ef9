# escape on Kubernetes: `kubectl apply -k deploy/k8s/base` (or deploy/k8s/gpu for a learner
# on one GPU). The image is escape:local (deploy/build-image.sh, then load it into your
# cluster or push it to your registry and set `images:` below).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: escape
labels:
  - pairs: {app.kubernetes.io/part-of: escape}
resources:
  - namespace.yaml
  - replay.yaml
  - learner.yaml
  - actor.yaml
  - evaluator.yaml
  - serve.yaml
configMapGenerator:
  - name: escape-config
    files: [cluster.toml]  # a copy of deploy/cluster.toml (kustomize reads only below this folder; CI checks they match)
images:
  - name: escape
    newName: escape
    newTag: local
