# KEDA instead of k8s/worker-autoscaler.yaml (apply one or the other: KEDA
# makes its own HorizontalPodAutoscaler for the Deployment). It reads the
# coordinator's metrics from Prometheus directly, needs no Prometheus
# Adapter, and scales the workers to zero while the farm is idle.
#
# Workers wanted = tasks leased + tasks queued / 8: never fewer than the
# workers holding a lease (a worker holds the one it renders, and briefly up
# to two more whose results are still uploading), so a draining queue does
# not stop busy workers, and one more worker per 8 queued tasks while there
# is a queue.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: farm-worker
  labels:
    app.kubernetes.io/name: render-farm
    app.kubernetes.io/component: worker
spec:
  scaleTargetRef:
    name: farm-worker
  # No queue and no lease for cooldownPeriod seconds: no worker pods.
  minReplicaCount: 0
  maxReplicaCount: 32
  pollingInterval: 15
  cooldownPeriod: 300
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        # A worker that leaves mid-task costs that task's work: scale down slowly.
        scaleDown:
          stabilizationWindowSeconds: 300
  triggers:
    - type: prometheus
      metadata:
        # Your Prometheus; it scrapes the coordinator through the pod's
        # prometheus.io/* annotations (k8s/coordinator.yaml).
        serverAddress: http://prometheus-server.monitoring.svc:80
        query: max(farm_tasks_leased) + max(farm_queue_depth) / 8
        # Replicas = ceil(query / threshold).
        threshold: "1"
