"""MLflow setup shared by every job: explicit tracking URI, explicit artifact location.

MLflow ≥ 3.13 refuses the old ``./mlruns`` file store, so the default store is
``sqlite:///<cwd>/mlflow.db`` with artifacts under ``<cwd>/mlartifacts``; ``MLFLOW_TRACKING_URI``
is honoured. Lightning's ``MLFlowLogger`` reads that variable only at import time, so jobs pass the
URI explicitly (:func:`tracking_uri`).
"""

from __future__ import annotations

import os
from pathlib import Path


def tracking_uri(uri: str | None = None) -> str:
    """The URI to use: ``uri`` if given, else ``$MLFLOW_TRACKING_URI``, else local SQLite."""
    if uri:
        return uri
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return f"sqlite:///{Path.cwd() / 'mlflow.db'}"


def artifact_root(uri: str) -> str | None:
    """Explicit artifact location for new experiments in a local store (None for servers)."""
    if uri.startswith("sqlite:///"):
        db = Path(uri[len("sqlite:///"):])
        return (db.parent / "mlartifacts").resolve().as_uri()
    return None


def get_experiment_id(name: str, uri: str | None = None) -> str:
    """Create (with an explicit artifact location) or fetch an experiment; returns its id."""
    import mlflow

    uri = tracking_uri(uri)
    mlflow.set_tracking_uri(uri)
    exp = mlflow.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    return mlflow.create_experiment(name, artifact_location=artifact_root(uri))


def start_job_run(experiment: str, run_name: str, uri: str | None, args) -> object:
    """A job's MLflow run, entered, with the job's command-line ``args`` (a Namespace) logged as
    its parameters; the caller ends it (``run.__exit__``)."""
    import mlflow

    run = start_run(experiment, run_name=run_name, uri=uri)
    run.__enter__()
    mlflow.log_params({k: str(v) for k, v in vars(args).items()})
    return run


def start_run(experiment: str, run_name: str | None = None, uri: str | None = None, **kwargs):
    """``mlflow.start_run`` in ``experiment`` on the resolved store (a context manager)."""
    import mlflow

    exp_id = get_experiment_id(experiment, uri)
    return mlflow.start_run(experiment_id=exp_id, run_name=run_name, **kwargs)
