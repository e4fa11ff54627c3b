# Values for the prometheus-community/prometheus-adapter Helm chart: serve the pods' gauge
# particlepose_queue_depth through the custom metrics API, where hpa.yaml reads it.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter -n monitoring \
#     -f deploy/prometheus-adapter-values.yaml --set prometheus.url=http://prometheus-server.monitoring.svc
# Assumes Prometheus labels each pod's series with `namespace` and `pod` (the kubernetes-pods
# scrape job does); rename the overrides below if yours differ.
rules:
  default: false
  custom:
    - seriesQuery: 'particlepose_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace:
            resource: namespace
          pod:
            resource: pod
      name:
        matches: "^particlepose_queue_depth$"
        as: "particlepose_queue_depth"
      # The gauge is sampled at scrape time; a 1-minute mean keeps one burst from scaling out.
      metricsQuery: 'avg(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
