# kubectl apply -k deploy/
# Set the image you pushed with `kustomize edit set image particlepose=REGISTRY/particlepose:TAG`
# (or edit `images` below).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
configMapGenerator:
  # The hash suffix kustomize adds to the name rolls the pods when server.toml changes.
  - name: particlepose-config
    files:
      - server.toml
images:
  - name: particlepose
    newTag: "0.1.0"
