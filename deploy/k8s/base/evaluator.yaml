# The evaluator: follows the learner's weights; a Table I row (follow.csv) and an MCAP log
# per evaluated version on its volume claim. --keep-mcap 200 keeps the newest 200 logs (5
# episodes each, at most ~10 MB: ~2 GB), well inside the 10Gi claim. It is also the
# promotion gate (--promote /data/logs/gate): each version scored on 260 gate episodes as
# robots get it, promoted only when at least as good as the shipped checkpoint and every
# earlier promotion (docs/DISTRIBUTED.md, "The promotion gate").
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
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      automountServiceAccountToken: false
      containers:
        - name: evaluator
          image: escape
          args: [eval, --method, ppo, --follow, "learner-0.learner:50052", --follow-csv, /data/logs/follow.csv, --mcap, /data/logs, --per-category, "20", --threads, "1", --keep-mcap, "200", --listen, "0.0.0.0:50054", --promote, /data/logs/gate, --gate-per-group, "20"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
            - {name: ESCAPE_TLS_CERT, value: /var/run/escape/tls/server.pem}
            - {name: ESCAPE_TLS_KEY, value: /var/run/escape/tls/server-key.pem}
            - {name: ESCAPE_TLS_CA, value: /var/run/escape/tls/ca.pem}
            - {name: ESCAPE_TLS_CLIENT_CA, value: /var/run/escape/tls/ca.pem}
            - {name: ESCAPE_TOKEN_FILE, value: /var/run/escape/token/actor-token}
          ports:
            - {name: grpc, containerPort: 50054}
          # Health and status on 50054 (escape status shows versions evaluated, the last
          # success and SPL); the first evaluation waits for the learner's first weights.
          readinessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50054"]}
            periodSeconds: 10
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50054"]}
            initialDelaySeconds: 10
            periodSeconds: 20
            timeoutSeconds: 4
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: logs, mountPath: /data/logs}
            - {name: config, mountPath: /etc/escape, readOnly: true}
            - {name: tls, mountPath: /var/run/escape/tls, readOnly: true}
            - {name: token, mountPath: /var/run/escape/token, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: logs
          persistentVolumeClaim: {claimName: logs}
        - name: config
          configMap: {name: escape-config}
        - name: tls
          secret: {secretName: escape-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: escape-actor-token, defaultMode: 0440}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
