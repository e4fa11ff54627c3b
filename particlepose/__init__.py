"""The ``particlepose`` command and what runs around the service: the demo, the benchmarks and
the load test. It sits above every other package and nothing imports it."""
