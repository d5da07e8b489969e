"""jupyterhub/grading-job.yaml, the class graded as a Kubernetes indexed Job (not run here: no
cluster), checked against the Kubernetes API's own models and against ``rlcourse grade``.

The ``kubernetes`` client's models are generated from the API's OpenAPI schema: deserialising an
object into its model checks every field's type and that required fields are there, and
serialising it back gives exactly the manifest only if no field was misspelled or misplaced
(an unknown field is dropped on the way in)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from kubernetes import client

from rlcourse.grader import batch, cli

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "jupyterhub" / "grading-job.yaml"
MODELS = {("v1", "Service"): "V1Service", ("apps/v1", "StatefulSet"): "V1StatefulSet",
          ("batch/v1", "Job"): "V1Job"}


def documents() -> list[dict]:
    return [d for d in yaml.safe_load_all(MANIFEST.read_text()) if d]


def as_model(doc: dict):
    api = client.ApiClient()
    model = api.deserialize(json.dumps(doc), MODELS[doc["apiVersion"], doc["kind"]],
                            "application/json")
    return api, model


@pytest.mark.parametrize("doc", documents(), ids=lambda d: d["kind"])
def test_each_object_is_what_the_api_reads(doc):
    api, model = as_model(doc)  # raises ValueError on a missing required field
    assert api.sanitize_for_serialization(model) == doc


def test_the_manifest_holds_the_gradebook_and_the_job():
    kinds = sorted(d["kind"] for d in documents())
    assert kinds == ["Job", "Service", "StatefulSet"]


def job() -> dict:
    (found,) = [d for d in documents() if d["kind"] == "Job"]
    return found


def container_env(container: dict) -> dict[str, str]:
    return {e["name"]: e.get("value") for e in container["env"]}


def test_one_pod_per_partition():
    spec = job()["spec"]
    (grader,) = spec["template"]["spec"]["containers"]
    assert spec["completionMode"] == "Indexed"
    assert spec["completions"] == spec["parallelism"] == int(container_env(grader)["PARTS"])


@pytest.mark.parametrize("index", [0, 7])
def test_each_pod_runs_a_command_rlcourse_grade_reads(index):
    """The pod's shell line, with its variables as Kubernetes sets them, parses as
    ``rlcourse grade`` with partition ``index`` of PARTS, on the course its volume mounts."""
    pod = job()["spec"]["template"]["spec"]
    (grader,) = pod["containers"]
    assert grader["command"] == ["sh", "-c"]
    line = grader["args"][0]
    env = dict(container_env(grader), JOB_COMPLETION_INDEX=str(index), GRADEBOOK_PASSWORD="pw")
    words = shlex.split(line)
    assert words[0] == "exec" and words[1] == "rlcourse"
    expanded = [_expand(word, env) for word in words[2:]]
    args = cli.parse_args(expanded)
    assert (args.command, args.assignment) == ("grade", env["ASSIGNMENT"])
    assert batch.parse_partition(args.partition) == (index, int(env["PARTS"]))
    assert args.nbgrader_options == [
        "--CourseDirectory.db_url=postgresql+psycopg2://grader:pw@rlcourse-gradebook/rlcourse"]
    # the course is the working folder (rlcourse grade's default), on the shared volume
    (mount,) = grader["volumeMounts"]
    assert grader["workingDir"] == mount["mountPath"]
    (volume,) = pod["volumes"]
    assert volume["name"] == mount["name"]
    assert volume["persistentVolumeClaim"]["claimName"] == "rlcourse-course"


def _expand(word: str, env: dict[str, str]) -> str:
    for name in sorted(env, key=len, reverse=True):
        word = word.replace(f"${name}", env[name])
    assert "$" not in word, f"an unset variable in the pod's command: {word}"
    return word


def test_the_grader_pods_get_the_instructors_sandbox():
    """The security context that lets bubblewrap make its namespaces is the one the Zero to
    JupyterHub hook gives the instructors' servers, in a user namespace of the pod's own."""
    pod = job()["spec"]["template"]["spec"]
    values = yaml.safe_load((ROOT / "jupyterhub" / "zero-to-jupyterhub.yaml").read_text())
    hook = values["hub"]["extraConfig"]["rlcourse-grading-sandbox"]
    spawner = SimpleNamespace(user=SimpleNamespace(groups=[SimpleNamespace(name="instructors")]),
                              extra_pod_config={}, extra_container_config={})
    scope = {"c": SimpleNamespace(KubeSpawner=SimpleNamespace())}
    exec(hook, scope)  # the repository's own hook, run on a stand-in spawner
    scope["c"].KubeSpawner.pre_spawn_hook(spawner)
    assert pod["hostUsers"] is spawner.extra_pod_config["hostUsers"] is False
    (grader,) = pod["containers"]
    assert grader["securityContext"] == spawner.extra_container_config["securityContext"]
    assert grader["image"] == "{name}:{tag}".format(**values["singleuser"]["image"])


def test_the_gradebook_service_reaches_postgres():
    docs = {d["kind"]: d for d in documents()}
    service, database = docs["Service"], docs["StatefulSet"]
    assert service["spec"]["selector"] == database["spec"]["template"]["metadata"]["labels"]
    (postgres,) = database["spec"]["template"]["spec"]["containers"]
    assert service["spec"]["ports"][0]["targetPort"] == postgres["ports"][0]["containerPort"]
    host = service["metadata"]["name"]
    (grader,) = job()["spec"]["template"]["spec"]["containers"]
    assert f"@{host}/rlcourse" in grader["args"][0]
    assert (secrets(postgres)["POSTGRES_PASSWORD"] == secrets(grader)["GRADEBOOK_PASSWORD"]
            == {"name": "rlcourse-gradebook", "key": "password"})


def secrets(container: dict) -> dict[str, dict]:
    return {e["name"]: e["valueFrom"]["secretKeyRef"] for e in container["env"]
            if "valueFrom" in e}
