# escape on Kubernetes: `kubectl apply -k deploy/k8s/base` (or deploy/k8s/gpu for a learner
# on one GPU). The image is escape:local (deploy/build-image.sh, then load it into your
# cluster or push it to your registry and set `images:` below).
#
# First, the certificates and tokens (kept out of git; deploy/k8s/base/secrets/.gitignore):
#   escape certs --out deploy/k8s/base/secrets --token \
#     --hosts replay-0.replay,learner-0.learner,serve,serve.escape.svc,localhost,127.0.0.1
# Every gRPC port then serves mutual TLS and asks for a token; the actors and the evaluator
# hold the actors' token (scope `actor`). Rotate: the same command with --force, then
# `kubectl apply -k` again (the Secrets' names change with their content, so every pod
# restarts with the new files). docs/DISTRIBUTED.md, "Security".
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: escape
labels:
  - pairs: {app.kubernetes.io/part-of: escape}
resources:
  - namespace.yaml
  - networkpolicy.yaml
  - replay.yaml
  - learner.yaml
  - actor.yaml
  - evaluator.yaml
  - serve.yaml
configMapGenerator:
  - name: escape-config
    files: [cluster.toml]  # a copy of deploy/cluster.toml (kustomize reads only below this folder; CI checks they match)
secretGenerator:
  - name: escape-tls
    files: [secrets/ca.pem, secrets/server.pem, secrets/server-key.pem]
  - name: escape-token
    files: [secrets/token]
  - name: escape-actor-token
    files: [secrets/actor-token]
images:
  - name: escape
    newName: escape
    newTag: local
