"""The MLflow model registry and evaluation results on the training run they evaluate.

A trained policy is a version of the registered model ``acot-<benchmark>`` (one version per training run,
its source the run's ``policy`` artifacts, tagged with the weights digest); an evaluation logs its results
as ``eval/<benchmark>/<method>/...`` metrics onto the training run of the policy it evaluated and tags the
policy's model version with them, so the MLflow compare view puts success next to every training param.
``acot serve policy=models:/<name>/<version>`` (or ``@<alias>``) fetches a registered policy.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path

from acot.train.tracking import RUN_FILE

MODELS_URI = re.compile(r"^models:/(?P<name>[^/@]+)(/(?P<version>\d+)|@(?P<alias>[\w-]+))$")


def model_name(benchmark: str) -> str:
    return f"acot-{benchmark}"


def register_policy(uri: str, name: str, run_id: str, tags: Mapping[str, str]) -> str:
    """A new version of ``name`` from the run's ``policy`` artifacts. -> its version number."""
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(uri, registry_uri=uri)
    existing = client.search_model_versions(f"name = '{name}' and run_id = '{run_id}'")
    if existing:  # the same command again (a resumed, finished run): no second version
        return str(existing[0].version)
    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name, description="ACoT-VLA policies trained by acot (acot train)")
    version = client.create_model_version(name, f"runs:/{run_id}/policy", run_id=run_id, tags=dict(tags))
    return str(version.version)


def training_run_of(policy_dir: Path) -> tuple[str, str] | None:
    """(tracking URI, run id) of the `acot train` run that wrote ``<run>/policy``, where it recorded one."""
    record = Path(policy_dir).parent / RUN_FILE
    if not record.is_file():
        return None
    saved = json.loads(record.read_text())
    return saved["tracking_uri"], saved["run_id"]


def log_evaluation(
    uri: str, run_id: str, prefix: str, metrics: Mapping[str, float], tags: Mapping[str, str]
) -> None:
    """``prefix/<key>`` metrics and tags onto the training run ``run_id``, and the tags onto its model
    versions (e.g. eval/sim/policy/success_rate)."""
    import time

    from mlflow import MlflowClient
    from mlflow.entities import Metric

    client = MlflowClient(uri, registry_uri=uri)
    now = int(time.time() * 1000)
    client.log_batch(run_id, metrics=[Metric(f"{prefix}/{k}", float(v), now, 0) for k, v in metrics.items()])
    for key, value in tags.items():
        client.set_tag(run_id, key, value)
    for version in client.search_model_versions(f"run_id = '{run_id}'"):
        for key, value in tags.items():
            client.set_model_version_tag(version.name, version.version, key, value)


def fetch_policy(uri: str, model_uri: str, cache: Path) -> tuple[Path, str]:
    """Download a registered policy (``models:/<name>/<version>`` or ``models:/<name>@<alias>``) into
    ``cache/<name>/<version>-<digest of the store and run>`` (once). -> (the policy directory, the run id)."""
    from mlflow import MlflowClient
    from mlflow.artifacts import download_artifacts
    from mlflow.exceptions import MlflowException

    match = MODELS_URI.match(model_uri)
    if match is None:
        raise ValueError(f"policy={model_uri}: use models:/<name>/<version> or models:/<name>@<alias>")
    client = MlflowClient(uri, registry_uri=uri)
    name = match["name"]
    try:
        if match["alias"]:
            version = client.get_model_version_by_alias(name, match["alias"])
        else:
            version = client.get_model_version(name, match["version"])
    except MlflowException as e:
        raise ValueError(f"policy={model_uri}: not in the model registry of {uri} ({e.message})") from None
    # keyed by the store and the run too: two projects' mlflow.db both have an acot-sim version 1
    key = hashlib.sha256(f"{uri}\n{version.run_id}".encode()).hexdigest()[:12]
    target = Path(cache) / name / f"{version.version}-{key}"
    if not target.is_dir():  # downloaded beside it, then moved in whole: a partial download never counts
        target.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
            try:
                download_artifacts(
                    run_id=version.run_id, artifact_path="policy", dst_path=tmp, tracking_uri=uri
                )
            except MlflowException as e:
                raise ValueError(
                    f"policy={model_uri}: its artifacts could not be downloaded ({e.message})"
                ) from None
            os.replace(Path(tmp) / "policy", target)  # download_artifacts keeps the artifact's directory name
    return target, version.run_id
