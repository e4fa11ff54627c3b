apiVersion: apps/v1
kind: Deployment
metadata:
  name: particlepose
  labels:
    app.kubernetes.io/name: particlepose
    app.kubernetes.io/component: server
spec:
  # The HPA (hpa.yaml) owns the replica count once it runs; this is the size before it acts.
  replicas: 1
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: particlepose
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod needs a free GPU to start; with none spare, set maxSurge 0 and maxUnavailable 1.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: particlepose
        app.kubernetes.io/component: server
      annotations:
        # For a Prometheus whose scrape config honours these annotations (the community chart's
        # kubernetes-pods job does); with the Prometheus Operator, use a PodMonitor instead.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: health turns NOT_SERVING, in-flight calls get grace_s (10 s) to finish, then the
      # batcher drains its queue; leave room for all of it.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # GPU node pools are usually tainted so that only GPU workloads land there.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: particlepose
          image: particlepose
          imagePullPolicy: IfNotPresent
          # Appended to the image's ENTRYPOINT (particlepose serve --device auto --host 0.0.0.0 ...).
          args: ["--config", "/etc/particlepose/server.toml"]
          # A bearer token for every call but health checks (so the probes need none):
          # env:
          #   - name: PARTICLEPOSE_AUTH_TOKEN
          #     valueFrom:
          #       secretKeyRef: {name: particlepose-auth, key: token}
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          resources:
            # Extended resources such as GPUs cannot be overcommitted: request = limit = 1.
            requests:
              cpu: "2"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
          # Native gRPC probes (grpc.health.v1, service ""). They take a port number only, not a
          # port name, and speak plaintext: a server run with TLS needs exec probes instead.
          # Start-up: loading the model and the warm-up estimate happen before SERVING; up to 5 min.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          # Readiness takes a pod out of the Services' endpoints (and the headless DNS answer)
          # while it is NOT_SERVING, e.g. draining after SIGTERM.
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # Liveness restarts a wedged server. Health checks run on spare RPC threads outside the
          # `workers` limit, so a pod whose every slot is busy still passes; a failure means the
          # process stopped answering. 3 × 10 s rides out a long GC pause or a CPU-starved moment
          # without restarting a pod whose model took minutes to load.
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/particlepose
              readOnly: true
            - name: tmp
              mountPath: /tmp
            # ~/.cache: the one place in the home folder that libraries (and the server's
            # optional caches) write to.
            - name: cache
              mountPath: /home/particlepose/.cache
            # Your own objects or checkpoint: mount them over the bundled ones, e.g.
            # - name: objects
            #   mountPath: /opt/particlepose/assets/objects
            #   readOnly: true
            # - name: model   # a folder with default.safetensors and default.json
            #   mountPath: /opt/particlepose/assets/model
            #   readOnly: true
      volumes:
        - name: config
          configMap:
            name: particlepose-config
        # The root filesystem is read-only; Python and torch may still want a scratch directory.
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: cache
          emptyDir:
            sizeLimit: 2Gi
        # - name: objects
        #   persistentVolumeClaim:
        #     claimName: particlepose-objects
        # - name: model
        #   persistentVolumeClaim:
        #     claimName: particlepose-model
