# Scales the workers on the coordinator's queue: `farm_queue_depth` (tasks
# waiting for a worker) and `farm_tasks_leased` (tasks being rendered),
# served to the HPA as external metrics by the Prometheus Adapter (see
# README.md for its rules). The HPA takes the larger of the two answers:
# one worker per 8 queued tasks keeps every worker busy while the queue
# drains, and one per leased task keeps the busy workers once it has.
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
    - type: External
      external:
        metric:
          name: farm_tasks_leased
        target:
          type: AverageValue
          averageValue: "1"
  behavior:
    # A worker that leaves mid-task costs that task's work: scale down slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
