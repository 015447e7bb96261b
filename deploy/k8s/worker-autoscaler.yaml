# Scales the workers on the coordinator's queue: `farm_queue_depth` (tasks
# waiting for a worker), served to the HPA as an external metric by the
# Prometheus Adapter (see README.md for its rule). About 8 queued tasks per
# worker keeps every worker busy while the queue drains.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: farm-worker
  labels:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: worker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: farm-worker
  minReplicas: 1
  maxReplicas: 32
  metrics:
    - type: External
      external:
        metric:
          name: farm_queue_depth
        target:
          type: AverageValue
          averageValue: "8"
  behavior:
    # A worker that leaves mid-task costs that task's work: scale down slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
