# Scales on the frames waiting for a batch (particlepose_queue_depth, a gauge in server/metrics.py):
# it rises only when the GPU cannot keep up, unlike CPU usage, which says little about a GPU server.
# Needs the custom metrics API, e.g. prometheus-adapter with prometheus-adapter-values.yaml.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: particlepose
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: particlepose
  minReplicas: 1
  # One GPU each: no more than the cluster has GPUs for.
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: particlepose_queue_depth
        target:
          # Frames queued per pod, averaged over the pods (and over 1 min by the adapter rule);
          # max_queue_size is 64, so this acts long before requests are refused.
          type: AverageValue
          averageValue: "4"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # A GPU pod takes minutes to come back (image pull, model load, warm-up): shrink slowly.
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
