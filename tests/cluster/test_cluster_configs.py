"""The configs of cluster/ for real clusters: valid, secure, and consistent.

No cloud, Kubernetes or Ray cluster is contacted: the launcher config goes
through the validation that `ray up` runs before it talks to AWS, and the
KubeRay manifests, the Dockerfile and the README are read as text.
"""

import copy
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
CLUSTER = ROOT / "cluster"
LAUNCHER = CLUSTER / "launcher" / "aws-gpu.yaml"
RAYCLUSTER = CLUSTER / "kuberay" / "raycluster.yaml"
RAYJOB = CLUSTER / "kuberay" / "rayjob.yaml"
NETWORKPOLICY = CLUSTER / "kuberay" / "networkpolicy.yaml"
DOCKERFILE = CLUSTER / "Dockerfile"
README = CLUSTER / "README.md"

SECRET = "dve-rllib-ray-auth"
ENTRYPOINT_PREFIX = ["rllib", "train", "file"]


# --------------------------------------------------------------------------
# The pins and the README's install commands
# --------------------------------------------------------------------------


def _pins() -> dict[str, str]:
    """The exact versions pyproject.toml pins, by package name."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pins = {}
    for dep in deps:
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)(\[[^\]]*\])?==([^,;\s]+)", dep.strip())
        if match:
            pins[match.group(1).lower()] = match.group(3)
    return pins


def _normalise(command: str) -> str:
    return " ".join(command.split())


def readme_install_commands() -> list[str]:
    """The commands of the first bash block under the README's "### Installing"."""
    text = README.read_text()
    section = text.split("### Installing", 1)
    assert len(section) == 2, "cluster/README.md has no '### Installing' section"
    block = re.search(r"```bash\n(.*?)```", section[1], re.S)
    assert block, "the Installing section has no ```bash block"
    lines = [line.strip() for line in block.group(1).splitlines()]
    return [_normalise(line) for line in lines if line and not line.startswith("#")]


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), _normalise(rest)))
    return out


def dockerfile_pip_installs() -> list[str]:
    return [
        rest
        for word, rest in dockerfile_instructions()
        if word == "RUN" and rest.startswith("pip install")
    ]


def _base_image_ray_version() -> str:
    [base] = [rest for word, rest in dockerfile_instructions() if word == "FROM"]
    return base.partition(":")[2].partition("-")[0]


def test_readme_install_commands_are_pip_installs_of_the_pinned_torch_and_this_repo():
    commands = readme_install_commands()
    torch = _pins()["torch"]
    assert len(commands) == 2, commands
    first, second = commands
    assert re.fullmatch(
        rf"pip install torch=={re.escape(torch)} --index-url https://download\.pytorch\.org/whl/cu\d+",
        first,
    ), first
    assert second == "pip install -e ."


def test_dockerfile_installs_are_the_readme_commands():
    readme = readme_install_commands()
    docker = dockerfile_pip_installs()
    # Both ways: nothing installed that the README does not say, nothing left out.
    assert docker == readme
    # And directly: the torch the image installs is the one pyproject.toml pins.
    assert any(f"torch=={_pins()['torch']} " in f"{c} " for c in docker)


def test_dockerfile_base_image_is_the_pinned_ray_for_python_311_with_gpu():
    [base] = [rest for word, rest in dockerfile_instructions() if word == "FROM"]
    ray_pin = _pins()["ray"]
    image, _, tag = base.partition(":")
    assert image == "rayproject/ray"
    version, _, variant = tag.partition("-")
    # The pin may be "2.60.*": the image must be one release of it.
    assert re.fullmatch(re.escape(ray_pin).replace(r"\*", r"\d+"), version), (version, ray_pin)
    assert variant == "py311-gpu"
    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    assert "3.11" in requires or "<3.12" in requires


def test_dockerfile_copies_what_the_install_and_the_entrypoint_need():
    copies = " ".join(rest for word, rest in dockerfile_instructions() if word == "COPY")
    for path in ("pyproject.toml", "README.md", "dve_rllib", "tuned_examples"):
        assert path in copies, path
    for path in ("pyproject.toml", "README.md", "dve_rllib", "tuned_examples"):
        assert (ROOT / path).exists(), path
    workdirs = [rest for word, rest in dockerfile_instructions() if word == "WORKDIR"]
    assert workdirs == ["/home/ray/dve_rllib"]


# --------------------------------------------------------------------------
# Cluster launcher
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def launcher() -> dict:
    return yaml.safe_load(LAUNCHER.read_text())


def test_launcher_passes_rays_own_cluster_config_validation(launcher):
    pytest.importorskip("jsonschema")
    import ray.autoscaler
    from ray.autoscaler._private.util import prepare_config, validate_config

    # The schema is the one the installed ray package ships.
    assert (Path(ray.autoscaler.__file__).parent / "ray-schema.json").is_file()
    # What `ray up` does before it contacts the cloud: merge with the
    # provider's defaults, then validate against ray-schema.json.
    validate_config(prepare_config(launcher))


def test_launcher_raw_file_is_valid_against_the_schema(launcher):
    # Also without Ray's defaults: every key written here is a known one.
    import json

    import jsonschema
    import ray.autoscaler

    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    jsonschema.validate(launcher, schema)


def test_launcher_node_types(launcher):
    types = launcher["available_node_types"]
    head = launcher["head_node_type"]
    assert head in types
    workers = {name: t for name, t in types.items() if name != head}
    total_min = 0
    for name, node in workers.items():
        assert 0 <= node["min_workers"] <= node["max_workers"], name
        total_min += node["min_workers"]
    assert total_min <= launcher["max_workers"] <= sum(n["max_workers"] for n in workers.values())
    # GPU learner nodes hold the 4 learners of a paper-setting trial; CPU
    # nodes hold its 1 + 4 + 1 CPU bundles.
    gpu = [n for n in workers.values() if n["resources"].get("GPU", 0) >= 4]
    cpu = [
        n
        for n in workers.values()
        if n["resources"].get("GPU", 0) == 0 and n["resources"].get("CPU", 0) >= 6
    ]
    assert gpu and cpu
    assert launcher["provider"]["type"] == "aws"


def test_launcher_start_commands_use_token_auth_and_a_loopback_dashboard(launcher):
    for key in ("head_start_ray_commands", "worker_start_ray_commands"):
        starts = [c for c in launcher[key] if "ray start" in c]
        assert starts, key
        for command in starts:
            assert "RAY_AUTH_MODE=token" in command, command
            assert "0.0.0.0" not in command, command
    [head] = [c for c in launcher["head_start_ray_commands"] if "ray start" in c]
    assert "--dashboard-host=127.0.0.1" in head
    everything = yaml.safe_dump(launcher)
    assert "--dashboard-host=0.0.0.0" not in everything
    assert "--dashboard-host 0.0.0.0" not in everything


def test_launcher_copies_the_token_file_but_no_token(launcher):
    mounts = launcher["file_mounts"]
    assert mounts.get("~/.ray/auth_token") == "~/.ray/auth_token"
    assert "RAY_AUTH_TOKEN=" not in yaml.safe_dump(launcher)


def _default_key_path_under(home: str, monkeypatch) -> str:
    """The checkpoint key's default path (no DVE_CHECKPOINT_KEY_PATH, no XDG_CONFIG_HOME)."""
    from dve_rllib.checkpoint.manifest import KEY_PATH_ENV, default_key_path

    monkeypatch.delenv(KEY_PATH_ENV, raising=False)
    monkeypatch.delenv("XDG_CONFIG_HOME", raising=False)
    monkeypatch.setenv("HOME", home)
    return str(default_key_path())


def test_launcher_copies_the_checkpoint_key_to_its_default_path_owner_only(launcher, monkeypatch):
    # A trial signs on the worker that runs it, the driver verifies on the
    # head: every node needs the key of this machine, where the code looks.
    key = "~" + _default_key_path_under("/HOME", monkeypatch).removeprefix("/HOME")
    assert key == "~/.config/dve_rllib/checkpoint_key"
    assert launcher["file_mounts"].get(key) == key
    everything = yaml.safe_dump(launcher)
    assert "DVE_CHECKPOINT_KEY_PATH" not in everything  # the default path, on every node
    assert not re.search(r"\b[0-9a-f]{64}\b", LAUNCHER.read_text()), "a key must not be committed"
    # Mode 0600 (the directory 0700) before Ray starts: setup_commands run first.
    steps = [_normalise(part) for c in launcher["setup_commands"] for part in c.split("&&")]
    assert f"chmod 600 {key}" in steps
    assert f"chmod 700 {key.rsplit('/', 1)[0]}" in steps


def test_launcher_setup_commands_install_this_repo_as_the_readme_says(launcher):
    mounts = launcher["file_mounts"]
    [(remote, _)] = [(r, local) for r, local in mounts.items() if local == "."]
    steps = []
    for command in launcher["setup_commands"]:
        steps += [_normalise(part) for part in command.split("&&")]
    # The repository is synced to `remote` and installed from there with the
    # README's commands, in the README's order.
    assert f"cd {remote}" in steps
    after_cd = steps[steps.index(f"cd {remote}") + 1 :]
    readme = readme_install_commands()
    assert after_cd[: len(readme)] == readme
    assert launcher["docker"]["image"] == next(
        rest for word, rest in dockerfile_instructions() if word == "FROM"
    )


# --------------------------------------------------------------------------
# KubeRay
# --------------------------------------------------------------------------


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def _one(path: Path, kind: str) -> dict:
    [doc] = [d for d in _docs(path) if d.get("kind") == kind]
    return doc


@pytest.fixture(scope="module")
def raycluster() -> dict:
    return _one(RAYCLUSTER, "RayCluster")


@pytest.fixture(scope="module")
def rayjob() -> dict:
    return _one(RAYJOB, "RayJob")


def _cluster_specs(raycluster, rayjob):
    return [("RayCluster", raycluster["spec"]), ("RayJob", rayjob["spec"]["rayClusterSpec"])]


def _containers(spec: dict) -> list[tuple[str, dict]]:
    out = [("head", c) for c in spec["headGroupSpec"]["template"]["spec"]["containers"]]
    for group in spec["workerGroupSpecs"]:
        out += [(group["groupName"], c) for c in group["template"]["spec"]["containers"]]
    return out


def _has_token_env(container: dict) -> bool:
    env = {e["name"]: e for e in container.get("env", [])}
    mode = env.get("RAY_AUTH_MODE", {}).get("value")
    ref = env.get("RAY_AUTH_TOKEN", {}).get("valueFrom", {}).get("secretKeyRef", {})
    return mode == "token" and ref == {"name": SECRET, "key": "auth_token"}


@pytest.mark.parametrize("path", [RAYCLUSTER, RAYJOB], ids=lambda p: p.name)
def test_manifests_parse_and_name_their_api(path):
    docs = _docs(path)
    assert docs
    for doc in docs:
        assert doc["apiVersion"] and doc["kind"] and doc["metadata"]["name"]
    ray_docs = [d for d in docs if d["apiVersion"].startswith("ray.io/")]
    assert [d["apiVersion"] for d in ray_docs] == ["ray.io/v1"]


def test_raycluster_and_rayjob_kinds(raycluster, rayjob):
    assert raycluster["kind"] == "RayCluster"
    assert rayjob["kind"] == "RayJob"


def test_rayjob_runs_on_the_same_cluster_spec(raycluster, rayjob):
    """Equal but for the dashboard's address (the operator and submitter need the RayJob's)."""
    job_spec, cluster_spec = (
        copy.deepcopy(spec) for spec in (rayjob["spec"]["rayClusterSpec"], raycluster["spec"])
    )
    for spec in (job_spec, cluster_spec):
        del spec["headGroupSpec"]["rayStartParams"]["dashboard-host"]
    assert job_spec == cluster_spec


DASHBOARD_PORT = 8265
RAY_POD_LABEL = {"app.kubernetes.io/part-of": "dve-rllib"}
OPERATOR_LABEL = {"app.kubernetes.io/name": "kuberay-operator"}


def _pod_templates(spec: dict) -> list[tuple[str, dict]]:
    out = [("head", spec["headGroupSpec"]["template"])]
    return out + [(g["groupName"], g["template"]) for g in spec["workerGroupSpecs"]]


def test_raycluster_dashboard_listens_on_loopback_only(raycluster):
    # KubeRay passes --dashboard-host=0.0.0.0 unless rayStartParams says otherwise.
    params = raycluster["spec"]["headGroupSpec"]["rayStartParams"]
    assert params["dashboard-host"] == "127.0.0.1"
    # The head Service exposes no other way in: ClusterIP (test_no_public_address).


def test_rayjob_dashboard_is_reachable_only_through_the_network_policy(rayjob):
    spec = rayjob["spec"]["rayClusterSpec"]
    # The operator and the submitter pod reach the job API through the head Service.
    assert spec["headGroupSpec"]["rayStartParams"]["dashboard-host"] == "0.0.0.0"
    head_ports = {
        p["containerPort"]
        for c in spec["headGroupSpec"]["template"]["spec"]["containers"]
        for p in c.get("ports", [])
    }
    assert DASHBOARD_PORT in head_ports
    [policy] = _docs(NETWORKPOLICY)
    assert policy["apiVersion"] == "networking.k8s.io/v1" and policy["kind"] == "NetworkPolicy"
    # The policy selects the head pods of these manifests (KubeRay adds ray.io/node-type).
    selector = policy["spec"]["podSelector"]["matchLabels"]
    assert selector == {**RAY_POD_LABEL, "ray.io/node-type": "head"}
    head_labels = spec["headGroupSpec"]["template"]["metadata"]["labels"]
    assert RAY_POD_LABEL.items() <= head_labels.items()
    assert policy["spec"]["policyTypes"] == ["Ingress"]

    admitted_to_dashboard, other_rules = [], []
    for rule in policy["spec"]["ingress"]:
        ports = rule.get("ports")
        assert ports, "a rule without ports admits every port, the dashboard's too"
        covers = [
            p
            for p in ports
            if p.get("protocol", "TCP") == "TCP"
            and p["port"] <= DASHBOARD_PORT <= p.get("endPort", p["port"])
        ]
        if covers:
            admitted_to_dashboard.append(rule)
        else:
            other_rules.append(rule)
    # One rule reaches the dashboard, and it names who may: no rule without `from`.
    [dashboard_rule] = admitted_to_dashboard
    assert [p["port"] for p in dashboard_rule["ports"]] == [DASHBOARD_PORT]
    peers = dashboard_rule["from"]
    assert all("ipBlock" not in peer for peer in peers)
    assert {"podSelector": {"matchLabels": RAY_POD_LABEL}} in peers  # same namespace only
    assert {
        "namespaceSelector": {},
        "podSelector": {"matchLabels": OPERATOR_LABEL},
    } in peers
    assert len(peers) == 2
    # Every pod the admitted label must cover carries it: Ray's pods and the submitter.
    for name, template in _pod_templates(spec):
        assert RAY_POD_LABEL.items() <= template["metadata"]["labels"].items(), name
    submitter = rayjob["spec"]["submitterPodTemplate"]["metadata"]["labels"]
    assert RAY_POD_LABEL.items() <= submitter.items()
    # The other ports stay open (workers join through GCS, 6379, and Ray's other ports).
    open_tcp = [
        (p["port"], p.get("endPort", p["port"]))
        for rule in other_rules
        for p in rule["ports"]
        if p.get("protocol", "TCP") == "TCP"
    ]
    assert sorted(open_tcp) == [(1, DASHBOARD_PORT - 1), (DASHBOARD_PORT + 1, 65535)]
    assert all("from" not in rule for rule in other_rules)


def test_cluster_spec_fields_kuberay_requires(raycluster, rayjob):
    for where, spec in _cluster_specs(raycluster, rayjob):
        head = spec["headGroupSpec"]
        assert isinstance(head["rayStartParams"], dict), where
        assert head["template"]["spec"]["containers"], where
        assert spec["workerGroupSpecs"], where
        for group in spec["workerGroupSpecs"]:
            name = group["groupName"]
            assert isinstance(group["rayStartParams"], dict), (where, name)
            assert 0 <= group["minReplicas"] <= group["replicas"] <= group["maxReplicas"], (
                where,
                name,
            )
            assert group["template"]["spec"]["containers"], (where, name)
        for name, container in _containers(spec):
            assert container["name"] and container["image"], (where, name)
            resources = container["resources"]
            for kind in ("cpu", "memory"):
                assert kind in resources["requests"] and kind in resources["limits"], (
                    where,
                    name,
                    kind,
                )
        # KubeRay checks token auth against it (Ray >= 2.52): the image's Ray.
        assert spec["rayVersion"] == _base_image_ray_version(), where


def test_gpu_learners_and_cpu_env_runners(raycluster):
    spec = raycluster["spec"]
    gpus = {}
    for group in spec["workerGroupSpecs"]:
        [container] = group["template"]["spec"]["containers"]
        limits = container["resources"]["limits"]
        gpus[group["groupName"]] = int(limits.get("nvidia.com/gpu", 0))
        if "nvidia.com/gpu" in limits:
            # Kubernetes wants GPU requests equal to limits (or absent).
            assert (
                container["resources"]["requests"].get("nvidia.com/gpu", limits["nvidia.com/gpu"])
                == limits["nvidia.com/gpu"]
            )
    # One pod holds the 4 learners of a paper-setting trial.
    assert max(gpus.values()) >= 4
    assert 0 in gpus.values()
    [head] = spec["headGroupSpec"]["template"]["spec"]["containers"]
    assert "nvidia.com/gpu" not in head["resources"]["limits"]


def test_token_auth_everywhere(raycluster, rayjob):
    for where, spec in _cluster_specs(raycluster, rayjob):
        assert spec["authOptions"] == {"mode": "token", "secretName": SECRET}, where
        for name, container in _containers(spec):
            assert _has_token_env(container), (where, name)
        assert _has_token_env(spec["autoscalerOptions"]), where
    submitters = rayjob["spec"]["submitterPodTemplate"]["spec"]["containers"]
    assert submitters and all(_has_token_env(c) for c in submitters)
    for path in (RAYCLUSTER, RAYJOB):
        assert not [d for d in _docs(path) if d["kind"] == "Secret"], (
            "a token must not be committed"
        )


KEY_SECRET = "dve-rllib-checkpoint-key"
KEY_SECRET_ITEM = "checkpoint_key"
#: The group of the image's user (`ray`, uid 1000, group `users`): the Dockerfile's --chown.
IMAGE_GROUP = ("users", 100)


def test_every_ray_pod_reads_one_checkpoint_key_from_a_secret(raycluster, rayjob):
    """The Secret mounted read-only in every Ray pod, DVE_CHECKPOINT_KEY_PATH pointing at it."""
    from dve_rllib.checkpoint.manifest import KEY_PATH_ENV

    for where, spec in _cluster_specs(raycluster, rayjob):
        for group, template in _pod_templates(spec):
            pod = template["spec"]
            volumes = {v["name"]: v for v in pod["volumes"]}
            secrets = [v for v in volumes.values() if v.get("secret", {}).get("secretName") == KEY_SECRET]
            assert len(secrets) == 1, (where, group)
            [volume] = secrets
            # Owner-read only (YAML 0400 is octal); the pod's fsGroup gives the
            # image's user read access through its group.
            assert volume["secret"].get("defaultMode") == 0o400, (where, group)
            assert pod["securityContext"]["fsGroup"] == IMAGE_GROUP[1], (where, group)
            for container in pod["containers"]:
                mounts = [m for m in container["volumeMounts"] if m["name"] == volume["name"]]
                assert len(mounts) == 1 and mounts[0].get("readOnly") is True, (where, group)
                env = {e["name"]: e for e in container["env"]}
                assert env[KEY_PATH_ENV]["value"] == f"{mounts[0]['mountPath']}/{KEY_SECRET_ITEM}"
    chown = next(rest for word, rest in dockerfile_instructions() if word == "COPY")
    assert f"--chown=ray:{IMAGE_GROUP[0]}" in chown
    for path in (RAYCLUSTER, RAYJOB):
        assert not re.search(r"\b[0-9a-f]{64}\b", path.read_text()), "a key must not be committed"


def test_readme_makes_the_key_and_the_secret_the_configs_use(monkeypatch):
    text = README.read_text()
    default = _default_key_path_under("/HOME", monkeypatch).replace("/HOME", "$HOME", 1)
    command = (
        f"kubectl create secret generic {KEY_SECRET} --from-file={KEY_SECRET_ITEM}={default}"
    )
    assert command in _normalise(text)
    # How to make the key: the project's own function, at the default path.
    assert "from dve_rllib.checkpoint.manifest import checkpoint_key; checkpoint_key(create=True)" in text


def test_no_public_address(raycluster, rayjob):
    for path in (RAYCLUSTER, RAYJOB):
        for doc in _docs(path):
            assert doc["kind"] not in ("Ingress", "Route"), path.name
            if doc["kind"] == "Service":
                assert doc["spec"].get("type", "ClusterIP") == "ClusterIP", path.name
    for where, spec in _cluster_specs(raycluster, rayjob):
        assert spec["headGroupSpec"].get("serviceType", "ClusterIP") == "ClusterIP", where
        assert "ingress" not in {k.lower() for k in spec["headGroupSpec"]}, where


def test_storage_volume_is_mounted_everywhere_the_entrypoint_writes(raycluster, rayjob):
    args = shlex.split(rayjob["spec"]["entrypoint"])
    storage = args[args.index("--storage-path") + 1]
    if "://" in storage:
        return
    claims = {d["metadata"]["name"] for d in _docs(RAYJOB) if d["kind"] == "PersistentVolumeClaim"}
    for name, container in _containers(raycluster["spec"]):
        mounts = {m["mountPath"]: m["name"] for m in container.get("volumeMounts", [])}
        assert storage in mounts, name
    volumes = raycluster["spec"]["headGroupSpec"]["template"]["spec"]["volumes"]
    used = {
        v["persistentVolumeClaim"]["claimName"] for v in volumes if "persistentVolumeClaim" in v
    }
    assert used <= claims


def test_rayjob_entrypoint_trains_an_existing_tuned_example(rayjob):
    args = shlex.split(rayjob["spec"]["entrypoint"])
    assert args[:3] == ENTRYPOINT_PREFIX
    assert args[3] == "tuned_examples/plunder_dve.yaml"
    assert (ROOT / args[3]).is_file()
    # Joins the job's cluster rather than starting a local Ray.
    assert args[args.index("--ray-address") + 1] == "auto"
    # The relative path resolves in the image's copy of the repository.
    runtime_env = yaml.safe_load(rayjob["spec"]["runtimeEnvYAML"])
    assert runtime_env["working_dir"] == next(
        rest for word, rest in dockerfile_instructions() if word == "WORKDIR"
    )


def test_rayjob_entrypoint_is_a_valid_rllib_train_command_with_gpu_learners(rayjob, monkeypatch):
    # The project's own parser and the checks `rllib train` runs before Ray
    # starts; the trial then asks for the README's 6 CPUs and 4 GPUs.
    from dve_rllib.cli import train
    from dve_rllib.cli.main import build_parser

    # The job runs in the repository's copy (runtimeEnvYAML working_dir).
    monkeypatch.chdir(ROOT)
    args = build_parser().parse_args(shlex.split(rayjob["spec"]["entrypoint"])[1:])
    assert args.command == "train"
    data, source = train.experiments_of(args)
    [prepared] = train._prepare(data, source, args)
    assert prepared.algo_config.num_gpus_per_learner == 1
    assert prepared.algo_config.num_learners == 4
    assert prepared.resources == {"CPU": 6.0, "GPU": 4.0}


def test_images_of_the_manifests_are_one_image(raycluster, rayjob):
    images = {c["image"] for _, c in _containers(raycluster["spec"])}
    images |= {c["image"] for c in rayjob["spec"]["submitterPodTemplate"]["spec"]["containers"]}
    assert len(images) == 1
    [image] = images
    # Tagged with the CUDA build the Dockerfile installs.
    tag = re.search(r"whl/(cu\d+)", readme_install_commands()[0]).group(1)
    assert image.endswith(f"-{tag}")
