# A ClusterIP Service (one virtual IP, kube-proxy balances per TCP connection) for clients that
# hold one connection, Prometheus and ingress controllers; and a headless Service whose DNS name
# resolves to every ready pod, for clients that balance per call themselves (deploy/README.md).
apiVersion: v1
kind: Service
metadata:
  name: particlepose
  labels:
    app.kubernetes.io/name: particlepose
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: particlepose
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      # Plaintext HTTP/2: lets gRPC-aware proxies and gateways (Envoy, Istio, Gateway API)
      # balance per request instead of per connection.
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
---
apiVersion: v1
kind: Service
metadata:
  name: particlepose-headless
  labels:
    app.kubernetes.io/name: particlepose
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: particlepose
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
