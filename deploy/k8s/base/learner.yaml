# The learner: one pod with a stable address (the actors' weights streams), its checkpoint
# and actor.weights on a volume claim; it resumes from them after a restart.
apiVersion: v1
kind: Service
metadata:
  name: learner
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: learner}
  ports:
    - {name: grpc, port: 50052}
    - {name: metrics, port: 9102}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: learner}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9102"}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: escape
          args: [learner, --method, ppo, --replay, "replay-0.replay:50051", --listen, "0.0.0.0:50052", --out, /data/run, --metrics, "0.0.0.0:9102"]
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
            - {name: ESCAPE_TOKEN_FILE, value: /var/run/escape/token/token}
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9102}
          startupProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50052"]}
            periodSeconds: 5
            failureThreshold: 120
            timeoutSeconds: 4
          readinessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50052"]}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: [/usr/local/bin/escape, health, "127.0.0.1:50052"]}
            timeoutSeconds: 4
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "4", memory: 4Gi}
          volumeMounts:
            - {name: run, mountPath: /data/run}
            - {name: config, mountPath: /etc/escape, readOnly: true}
            - {name: tls, mountPath: /var/run/escape/tls, readOnly: true}
            - {name: token, mountPath: /var/run/escape/token, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: escape-config}
        - name: tls
          secret: {secretName: escape-tls, defaultMode: 0440}
        - name: token
          secret: {secretName: escape-token, defaultMode: 0440}
        - name: tmp
          emptyDir: {sizeLimit: 64Mi}
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 1Gi}
