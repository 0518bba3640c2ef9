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
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: escape
          args: [learner, --replay, "replay-0.replay:50051", --listen, "0.0.0.0:50052", --out, /data/run, --metrics, "0.0.0.0:9102"]
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9102}
          readinessProbe:
            grpc: {port: 50052}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50052}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "4", memory: 4Gi}
          volumeMounts:
            - {name: run, mountPath: /data/run}
            - {name: config, mountPath: /etc/escape, readOnly: true}
      volumes:
        - name: config
          configMap: {name: escape-config}
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 1Gi}
