# The actors: a Deployment to scale (kubectl -n escape scale deployment/actor --replicas=N);
# each pod takes its id (its seeds) from its host name.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: actor}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9103"}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true}
      terminationGracePeriodSeconds: 30
      containers:
        - name: actor
          image: escape
          args: [actor, --replay, "replay-0.replay:50051", --learner, "learner-0.learner:50052", --id-from-host, --listen, "0.0.0.0:50053", --metrics, "0.0.0.0:9103", --scene-cache, /cache/scenes]
          env:
            - {name: ESCAPE_CONFIG, value: /etc/escape/cluster.toml}
          ports:
            - {name: grpc, containerPort: 50053}
            - {name: metrics, containerPort: 9103}
          readinessProbe:
            grpc: {port: 50053}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50053}
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/escape, readOnly: true}
            # The training scenes, made once per pod and read back when its container
            # restarts (a minute saved each time).
            - {name: scenes, mountPath: /cache}
      volumes:
        - name: config
          configMap: {name: escape-config}
        - name: scenes
          emptyDir: {sizeLimit: 512Mi}
