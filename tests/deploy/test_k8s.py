"""deploy/k8s: every built-in resource passes the Kubernetes schema (PyPI `kubernetes-validate`, bundled schemas,
strict: unknown fields fail), every name a resource refers to exists, the probes run real commands, and KEDA's
ScaledObject counts every priority sub-list of the gpu queue, checked against tasks really queued in Redis."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "workers"))

from deploy_files import (  # noqa: E402
    HEARTBEAT_PATH,
    K8S_DIR,
    by_kind,
    check_command,
    containers,
    k8s_resources,
)

from services.contracts import BROKER_TRANSPORT_OPTIONS, MAX_PRIORITY, Queue  # noqa: E402

KUBERNETES_VERSION = "1.37"
CUSTOM_KINDS = {"ScaledObject", "TriggerAuthentication", "ServiceMonitor"}
"""KEDA's and the Prometheus Operator's custom resources: no schema in kubernetes-validate; checked field by field
below."""
WORKER_DEPLOYMENTS = ("lens-gpu-worker", "lens-cpu-worker", "lens-trainer")
GPU_DEPLOYMENTS = ("lens-gpu-worker", "lens-trainer")


def gpu_list_names(prefix: str = "") -> list[str]:
    """The Redis lists of the gpu queue. Kombu's Redis transport puts a message of priority step p in `queue` for
    p = 0 and in `queue + sep + p` otherwise; the farm's steps are 0..9 with sep ':' (asserted below), so ten lists:
    gpu, gpu:1, ..., gpu:9, each behind LENS_BROKER_KEY_PREFIX when one is set."""
    steps = BROKER_TRANSPORT_OPTIONS["priority_steps"]
    sep = BROKER_TRANSPORT_OPTIONS["sep"]
    return [prefix + (Queue.gpu.value if step == 0 else f"{Queue.gpu.value}{sep}{step}") for step in steps]


def config_data() -> dict[str, str]:
    return {key: value for cm in by_kind("ConfigMap").values() for key, value in cm["data"].items()}


def secret_data() -> dict[str, dict[str, str]]:
    return {name: secret["stringData"] for name, secret in by_kind("Secret").items()}


def test_every_builtin_resource_passes_the_strict_kubernetes_schema():
    from kubernetes_validate.utils import validate

    validated = set()
    for path, resource in k8s_resources():
        if resource["kind"] in CUSTOM_KINDS:
            continue
        # Raises kubernetes_validate.utils.ValidationError naming the field, e.g. "spec: Additional properties
        # are not allowed ('replicaz' was unexpected)".
        assert validate(resource, KUBERNETES_VERSION, strict=True) == KUBERNETES_VERSION, path
        validated.add((resource["kind"], resource["metadata"]["name"]))
    assert validated == {
        ("Namespace", "lens"), ("ConfigMap", "lens-config"), ("ConfigMap", "lens-worker-config"),
        ("Secret", "lens-api-secret"), ("Secret", "lens-database"), ("Secret", "lens-broker"), ("Secret", "lens-s3"),
        ("Secret", "lens-metrics-key"), ("Service", "lens-worker-metrics"),
        ("Job", "lens-migrate"), ("Deployment", "lens-api"), ("Service", "lens-api"),
        *(("Deployment", name) for name in WORKER_DEPLOYMENTS),
    }
    assert {res["kind"] for _, res in k8s_resources()} - {kind for kind, _ in validated} == CUSTOM_KINDS


def test_the_schema_check_catches_a_misspelt_field():
    from kubernetes_validate.utils import ValidationError, validate

    deployment = yaml.safe_load((K8S_DIR / "api.yaml").read_text().split("\n---\n")[0])
    deployment["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGett"] = {"path": "/readyz"}
    with pytest.raises(ValidationError, match="httpGett"):
        validate(deployment, KUBERNETES_VERSION, strict=True)


def test_kustomization_lists_every_manifest_and_every_resource_is_in_the_namespace():
    kustomization = yaml.safe_load((K8S_DIR / "kustomization.yaml").read_text())
    assert sorted(kustomization["resources"]) == sorted(
        path.name for path in K8S_DIR.glob("*.yaml") if path.name != "kustomization.yaml")
    assert kustomization["namespace"] == "lens"
    for _, resource in k8s_resources():
        if resource["kind"] != "Namespace":
            assert resource["metadata"]["namespace"] == "lens", resource["metadata"]["name"]
    images = {image["name"] for image in kustomization["images"]}
    used = {c["image"].split(":")[0] for d in by_kind("Deployment").values() for c in containers(d)}
    assert used == images == {"lens-farm/api", "lens-farm/worker", "lens-farm/trainer"}


def test_every_config_map_and_secret_a_container_reads_exists_with_its_keys():
    config_maps = by_kind("ConfigMap")
    secrets = secret_data()
    for name, deployment in by_kind("Deployment").items():
        for container in containers(deployment):
            for source in container.get("envFrom", []):
                if "configMapRef" in source:
                    assert source["configMapRef"]["name"] in config_maps, name
                else:
                    assert source["secretRef"]["name"] in secrets, name
            for variable in container.get("env", []):
                ref = variable["valueFrom"]["secretKeyRef"]
                assert variable["name"] in secrets[ref["name"]] and ref["key"] in secrets[ref["name"]], name


def test_every_process_gets_the_settings_it_needs():
    config_maps = by_kind("ConfigMap")
    secrets = secret_data()
    required = {"LENS_ENV", "LENS_SECRET_KEY", "LENS_DATABASE_URL", "LENS_BROKER_URL", "LENS_STORAGE_URL",
                "LENS_S3_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"}
    for name, deployment in by_kind("Deployment").items():
        (container,) = containers(deployment)
        names = {variable["name"] for variable in container.get("env", [])}
        for source in container.get("envFrom", []):
            if "configMapRef" in source:
                names |= set(config_maps[source["configMapRef"]["name"]]["data"])
            else:
                names |= set(secrets[source["secretRef"]["name"]])
        assert required <= names, (name, required - names)
    assert config_data()["LENS_ENV"] == "production"
    # The placeholder secret is too short for production (32 characters), so the pods refuse it at start.
    assert len(secrets["lens-api-secret"]["LENS_SECRET_KEY"]) < 32


def test_the_api_service_selects_the_api_pods_on_their_named_port():
    service = by_kind("Service")["lens-api"]
    deployment = by_kind("Deployment")["lens-api"]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert service["spec"]["selector"].items() <= labels.items()
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    for other in WORKER_DEPLOYMENTS:  # and nothing else
        assert not service["spec"]["selector"].items() <= by_kind("Deployment")[other]["spec"]["template"][
            "metadata"]["labels"].items()
    port_names = {port["name"] for port in containers(deployment)[0]["ports"]}
    assert {port["targetPort"] for port in service["spec"]["ports"]} <= port_names


def test_every_deployment_selects_its_own_pods():
    for name, deployment in by_kind("Deployment").items():
        labels = deployment["spec"]["template"]["metadata"]["labels"]
        assert deployment["spec"]["selector"]["matchLabels"] == {"app.kubernetes.io/name": name}
        assert labels["app.kubernetes.io/name"] == name


def test_api_probes_are_healthz_and_readyz_on_the_container_port():
    (container,) = containers(by_kind("Deployment")["lens-api"])
    assert container["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}
    assert container["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert container["startupProbe"]["httpGet"]["path"] == "/healthz"
    command = container["command"]
    assert {port["name"]: port["containerPort"] for port in container["ports"]} == {
        "http": int(command[command.index("--port") + 1])}
    assert check_command(command, where="lens-api") == "uvicorn --factory services.api.main:create_app"


def test_worker_probes_run_the_heartbeat_check_on_the_file_the_worker_writes():
    for name in WORKER_DEPLOYMENTS:
        (container,) = containers(by_kind("Deployment")[name])
        command = container["command"]
        assert check_command(command, where=name) in ("lens worker", "lens trainer")
        heartbeat = command[command.index("--heartbeat-file") + 1]
        assert heartbeat == HEARTBEAT_PATH
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            argv = container[probe]["exec"]["command"]
            assert check_command(argv, where=f"{name} {probe}") == "python -m workers.health"
            assert argv[3] == heartbeat and argv[argv.index("--max-age") + 1] == config_data()[
                "LENS_HEARTBEAT_MAX_AGE_S"], (name, probe)
        # A read-only root file system: the heartbeat and the cache (LENS_DATA_DIR) must be on mounted volumes.
        assert container["securityContext"]["readOnlyRootFilesystem"] is True
        mounts = {mount["mountPath"] for mount in container["volumeMounts"]}
        assert str(Path(heartbeat).parent) in mounts and config_data()["LENS_DATA_DIR"] in mounts


def test_pods_run_as_the_images_non_root_user():
    for name, deployment in by_kind("Deployment").items():
        pod = deployment["spec"]["template"]["spec"]
        assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] == 10001, name
        for container in pod["containers"]:
            assert container["securityContext"]["allowPrivilegeEscalation"] is False, name


def test_gpu_workloads_request_one_gpu_and_the_others_none():
    for name, deployment in by_kind("Deployment").items():
        pod = deployment["spec"]["template"]["spec"]
        (container,) = pod["containers"]
        resources = container["resources"]
        if name in GPU_DEPLOYMENTS:
            assert resources["requests"]["nvidia.com/gpu"] == resources["limits"]["nvidia.com/gpu"] == 1, name
            assert {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"} in pod["tolerations"]
            command = container["command"]
            assert command[command.index("--concurrency") + 1] == "1", name  # one task per GPU
        else:
            assert "nvidia.com/gpu" not in str(resources), name


def test_grace_periods_cover_a_render_chunk():
    # docs/deploy.md: size chunks to at most 300 s on the GPU; the GPU pods get 3 chunks of grace, 900 s.
    grace = {name: d["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
             for name, d in by_kind("Deployment").items()}
    assert grace == {"lens-api": 60, "lens-gpu-worker": 900, "lens-cpu-worker": 600, "lens-trainer": 900}
    assert grace["lens-gpu-worker"] == 3 * 300


def test_priority_steps_are_the_ones_the_triggers_assume():
    assert BROKER_TRANSPORT_OPTIONS["priority_steps"] == list(range(MAX_PRIORITY + 1))
    assert BROKER_TRANSPORT_OPTIONS["sep"] == ":"
    assert gpu_list_names() == ["gpu", "gpu:1", "gpu:2", "gpu:3", "gpu:4", "gpu:5", "gpu:6", "gpu:7", "gpu:8",
                                "gpu:9"]


def test_scaled_object_scales_the_gpu_deployment_on_every_priority_list():
    (scaled,) = by_kind("ScaledObject").values()
    spec = scaled["spec"]
    assert scaled["apiVersion"] == "keda.sh/v1alpha1"
    assert spec["scaleTargetRef"]["name"] == "lens-gpu-worker" and "lens-gpu-worker" in by_kind("Deployment")
    assert 1 <= spec["minReplicaCount"] <= spec["maxReplicaCount"]
    prefix = config_data().get("LENS_BROKER_KEY_PREFIX", "")
    triggers = spec["triggers"]
    assert {trigger["type"] for trigger in triggers} == {"redis"}
    assert sorted(trigger["metadata"]["listName"] for trigger in triggers) == sorted(gpu_list_names(prefix))
    # One metric: the sum of every list (separate triggers would scale on the largest list, not the total).
    names = [trigger["name"] for trigger in triggers]
    assert len(set(names)) == len(names)
    modifiers = spec["advanced"]["scalingModifiers"]
    assert sorted(term.strip() for term in modifiers["formula"].split("+")) == sorted(names)
    assert modifiers["metricType"] == "AverageValue" and float(modifiers["target"]) > 0
    # Running tasks are not in the lists: scale down slowly, one pod at a time.
    scale_down = spec["advanced"]["horizontalPodAutoscalerConfig"]["behavior"]["scaleDown"]
    assert scale_down["stabilizationWindowSeconds"] >= 900 >= 0 and scale_down["policies"][0]["value"] == 1


def test_keda_reaches_the_broker_lens_uses():
    (scaled,) = by_kind("ScaledObject").values()
    auth = by_kind("TriggerAuthentication")
    broker = urlparse(secret_data()["lens-broker"]["LENS_BROKER_URL"])
    target = by_kind("Deployment")[scaled["spec"]["scaleTargetRef"]["name"]]
    (container,) = containers(target)
    target_config = {key: value for source in container["envFrom"] if "configMapRef" in source
                     for key, value in by_kind("ConfigMap")[source["configMapRef"]["name"]]["data"].items()}
    for trigger in scaled["spec"]["triggers"]:
        metadata = trigger["metadata"]
        # addressFromEnv is read from the scale target's container environment.
        assert target_config[metadata["addressFromEnv"]] == f"{broker.hostname}:{broker.port}"
        assert metadata["databaseIndex"] == broker.path.lstrip("/")
        (ref,) = auth[trigger["authenticationRef"]["name"]]["spec"]["secretTargetRef"]
        assert ref["parameter"] == "password" and ref["key"] in secret_data()[ref["name"]]
        assert secret_data()[ref["name"]][ref["key"]] == broker.password


def test_the_trigger_lists_hold_every_queued_gpu_task(tmp_path):
    """Real Redis, real dispatch: one render chunk task at each job priority 0..9 goes to the gpu queue. Celery
    priority = 9 - job priority (services.contracts.celery_priority) gives steps 9..0, one message per list, so
    the ten trigger lists hold 10 messages in all, and Redis holds no gpu message anywhere else."""
    import redis as redis_client
    from farm_harness import RedisProcess

    from services.contracts import RenderChunkPayload, TaskName
    from services.dispatch import Dispatcher

    (scaled,) = by_kind("ScaledObject").values()
    list_names = [trigger["metadata"]["listName"] for trigger in scaled["spec"]["triggers"]]
    server = RedisProcess(tmp_path)
    dispatcher = Dispatcher(server.url)
    try:
        for priority in range(MAX_PRIORITY + 1):
            payload = RenderChunkPayload(job_id=f"job-{priority}", chunk_index=0)
            dispatcher.send(TaskName.render_chunk, payload, task_id=f"task-{priority}", priority=priority)
        client = redis_client.Redis(host="127.0.0.1", port=server.port)
        lengths = {name: client.llen(name) for name in list_names}
        assert lengths == dict.fromkeys(list_names, 1)
        queued_lists = {key.decode() for key in client.scan_iter() if client.type(key) == b"list"}
        assert queued_lists == set(list_names)
        client.close()
    finally:
        dispatcher.close()
        server.stop()


def test_manifests_carry_no_default_credentials():
    for name, data in secret_data().items():
        for key, value in data.items():
            secrets = re.findall(r"REPLACE_ME", value)
            assert secrets, f"{name}.{key} holds a value, not the REPLACE_ME placeholder"


def test_a_migration_job_brings_the_schema_to_the_newest_revision_and_the_api_only_checks_it():
    (job,) = by_kind("Job").values()
    (container,) = job["spec"]["template"]["spec"]["containers"]
    assert container["command"] == ["lens", "admin", "migrate"] and container["image"].startswith("lens-farm/api:")
    assert job["spec"]["template"]["spec"]["restartPolicy"] == "OnFailure"
    api = containers(by_kind("Deployment")["lens-api"])[0]
    database_ref = {v["name"]: v["valueFrom"]["secretKeyRef"] for v in container["env"]}["LENS_DATABASE_URL"]
    assert database_ref == {v["name"]: v["valueFrom"]["secretKeyRef"] for v in api["env"]}["LENS_DATABASE_URL"]
    assert config_data()["LENS_MIGRATE_ON_START"] == "false"


def _selected_pods(service: dict) -> list[str]:
    """Deployments whose pods `service` selects."""
    selector = service["spec"]["selector"].items()
    return sorted(name for name, deployment in by_kind("Deployment").items()
                  if selector <= deployment["spec"]["template"]["metadata"]["labels"].items())


def test_service_monitors_reach_the_api_and_every_worker_on_named_ports():
    services = by_kind("Service")
    monitors = by_kind("ServiceMonitor")
    assert set(monitors) == {"lens-api", "lens-workers"}
    reached = {}
    for name, monitor in monitors.items():
        assert monitor["apiVersion"] == "monitoring.coreos.com/v1"
        (service,) = [s for s in services.values()
                      if monitor["spec"]["selector"]["matchLabels"].items() <= s["metadata"]["labels"].items()]
        (endpoint,) = monitor["spec"]["endpoints"]
        assert endpoint["path"] == "/metrics"
        (port,) = [p for p in service["spec"]["ports"] if p["name"] == endpoint["port"]]
        for deployment in _selected_pods(service):
            (container,) = containers(by_kind("Deployment")[deployment])
            assert port["targetPort"] in {p["name"] for p in container["ports"]}, deployment
        reached[name] = _selected_pods(service)
    assert reached == {"lens-api": ["lens-api"], "lens-workers": sorted(WORKER_DEPLOYMENTS)}
    # The worker port is the one every worker serves its metrics on (LENS_METRICS_PORT).
    workers = services["lens-worker-metrics"]
    assert workers["spec"]["clusterIP"] == "None"  # headless: every pod is its own target
    for name in WORKER_DEPLOYMENTS:
        (container,) = containers(by_kind("Deployment")[name])
        (metrics,) = [p for p in container["ports"] if p["name"] == "metrics"]
        assert metrics["containerPort"] == int(config_data()["LENS_METRICS_PORT"])
    # The API's /metrics needs a key: the monitor sends the lens-metrics-key Secret as a Bearer token.
    auth = monitors["lens-api"]["spec"]["endpoints"][0]["authorization"]
    assert auth["type"] == "Bearer" and auth["credentials"]["key"] in secret_data()[auth["credentials"]["name"]]
