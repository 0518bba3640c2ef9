# The evaluator: follows the learner's weights; a Table I row (follow.csv) and an MCAP log
# per evaluated version on its volume claim. --keep-mcap 200 keeps the newest 200 logs (5
# episodes each, at most ~10 MB: ~2 GB), well inside the 10Gi claim.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: logs
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 10Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: evaluator
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: evaluator}
  template:
    metadata:
      labels: {app.kubernetes.io/name: evaluator}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: evaluator
          image: escape
          args: [eval, --follow, "learner-0.learner:50052", --follow-csv, /data/logs/follow.csv, --mcap, /data/logs, --per-category, "20", --threads, "1", --keep-mcap, "200"]
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: logs, mountPath: /data/logs}
            - {name: config, mountPath: /etc/escape, readOnly: true}
      volumes:
        - name: logs
          persistentVolumeClaim: {claimName: logs}
        - name: config
          configMap: {name: escape-config}
