apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  namespace: escape
spec:
  template:
    spec:
      nodeSelector: {nvidia.com/gpu.present: "true"}
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: learner
          # deploy/Dockerfile.cuda: the binary built with the `cuda` feature.
          image: escape:cuda
          # The SAC update on the GPU (learner.device; docs/DISTRIBUTED.md). The weights and
          # checkpoints it writes are the CPU image's format: actors and serve read them.
          args: [--set, learner.device=cuda, learner, --replay, "replay-0.replay:50051", --listen, "0.0.0.0:50052", --out, /data/run, --metrics, "0.0.0.0:9102"]
          resources:
            requests: {cpu: "2", memory: 4Gi, nvidia.com/gpu: "1"}
            limits: {cpu: "4", memory: 8Gi, nvidia.com/gpu: "1"}
