"""The Kubernetes manifests and compose file in deploy/, checked against each other, the image and
the server (its default ports, its config keys, the metrics it really exports)."""
from __future__ import annotations

import pytest
import yaml

from deploy_helpers import DEPLOY, final_stage, one
from server.settings import ServerConfig, config_from_mapping, read_config_file
from server.metrics import Metrics

GRPC_PORT = ServerConfig().port
METRICS_PORT = ServerConfig().metrics_port


def load(name: str) -> list[dict]:
    with open(DEPLOY / name) as f:
        docs = [d for d in yaml.safe_load_all(f) if d is not None]
    assert docs, f"{name} is empty"
    return docs


def kustomization() -> dict:
    return load("kustomization.yaml")[0]


def resources() -> list[dict]:
    """Every object `kubectl apply -k deploy/` creates from files (the ConfigMap is generated)."""
    return [doc for name in kustomization()["resources"] for doc in load(name)]


def the(kind: str, name: str | None = None) -> dict:
    found = [r for r in resources() if r["kind"] == kind and (name is None or r["metadata"]["name"] == name)]
    assert len(found) == 1, f"expected one {kind} {name or ''}, found {len(found)}"
    return found[0]


def deployment() -> dict:
    return the("Deployment")


def container() -> dict:
    (c,) = deployment()["spec"]["template"]["spec"]["containers"]
    return c


def pod_labels() -> dict:
    return deployment()["spec"]["template"]["metadata"]["labels"]


def test_every_yaml_file_parses_and_every_resource_is_named():
    for path in sorted(DEPLOY.glob("*.yaml")):
        assert load(path.name)
    for r in resources():
        assert r["apiVersion"] and r["kind"] and r["metadata"]["name"]


def test_deployment_selector_matches_its_pod_labels():
    selector = deployment()["spec"]["selector"]["matchLabels"]
    assert selector and selector.items() <= pod_labels().items()


def test_probes_are_native_grpc_on_the_declared_default_grpc_port():
    c = container()
    declared = {p["containerPort"] for p in c["ports"]}
    for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
        probe = c[kind]
        assert set(probe) & {"grpc", "httpGet", "tcpSocket", "exec"} == {"grpc"}, kind
        port = probe["grpc"]["port"]
        assert port == GRPC_PORT and port in declared, f"{kind} port {port}"


def test_container_declares_the_server_default_ports_named_for_the_services():
    ports = {p["name"]: p["containerPort"] for p in container()["ports"]}
    assert ports == {"grpc": GRPC_PORT, "metrics": METRICS_PORT}


def test_gpu_is_requested_and_limited():
    resources = container()["resources"]
    assert resources["requests"]["nvidia.com/gpu"] == 1
    assert resources["limits"]["nvidia.com/gpu"] == 1  # extended resources: request must equal limit
    for key in ("cpu", "memory"):
        assert resources["requests"][key] and resources["limits"][key]


def test_runs_as_the_image_non_root_user():
    pod = deployment()["spec"]["template"]["spec"]["securityContext"]
    assert pod["runAsNonRoot"] is True
    assert str(pod["runAsUser"]) == one("USER", final_stage()).args  # the user the image was built for
    c = container()["securityContext"]
    assert c["allowPrivilegeEscalation"] is False and c["capabilities"]["drop"] == ["ALL"]


@pytest.mark.parametrize("name, headless", [("particlepose", False), ("particlepose-headless", True)])
def test_services_select_the_pods_and_reach_the_grpc_port(name, headless):
    service = the("Service", name)
    selector = service["spec"]["selector"]
    assert selector and selector.items() <= pod_labels().items()
    assert (service["spec"].get("clusterIP") == "None") == headless
    named = {p["name"]: p["containerPort"] for p in container()["ports"]}
    (grpc_port,) = [p for p in service["spec"]["ports"] if p["name"] == "grpc"]
    target = grpc_port["targetPort"]
    assert (named[target] if isinstance(target, str) else target) == GRPC_PORT
    assert grpc_port["port"] == GRPC_PORT  # clients' dns:///particlepose-headless:50051 targets


def test_hpa_scales_the_deployment_on_a_metric_the_server_exports():
    hpa = the("HorizontalPodAutoscaler")
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["apiVersion"], ref["kind"], ref["name"]) == ("apps/v1", "Deployment", deployment()["metadata"]["name"])
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    exported = {m.name for m in Metrics().registry.collect()}
    (metric,) = hpa["spec"]["metrics"]
    name = metric["pods"]["metric"]["name"]
    assert name in exported, f"{name} is not a metric of server/metrics.py: {sorted(exported)}"
    # ... and the adapter rule is what serves that name to the custom metrics API.
    rules = yaml.safe_load((DEPLOY / "prometheus-adapter-values.yaml").read_text())["rules"]["custom"]
    assert any(r["name"]["as"] == name and name in r["seriesQuery"] for r in rules)


def test_config_file_is_a_valid_server_config_and_is_mounted():
    (generator,) = kustomization()["configMapGenerator"]
    (filename,) = generator["files"]
    config = config_from_mapping(read_config_file(DEPLOY / filename))  # unknown keys or bad values raise
    assert config.max_particles <= config.max_batch_particles
    volumes = {v["name"]: v for v in deployment()["spec"]["template"]["spec"]["volumes"]}
    (mount,) = [m for m in container()["volumeMounts"] if volumes[m["name"]].get("configMap")]
    assert volumes[mount["name"]]["configMap"]["name"] == generator["name"]
    args = container()["args"]
    assert args[args.index("--config") + 1] == f"{mount['mountPath']}/{filename}"


def test_compose_reserves_a_gpu_and_mounts_the_same_config():
    (compose,) = load("docker-compose.yaml")
    service = compose["services"]["particlepose"]
    (device,) = service["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
    assert any(p.split(":")[-1] == str(GRPC_PORT) for p in service["ports"])
    target = service["command"][service["command"].index("--config") + 1]
    assert f"./server.toml:{target}:ro" in service["volumes"]
