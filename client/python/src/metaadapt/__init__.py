"""metaadapt: the Python client of the metaadapt server (meta adaptation
with importance-weighted demonstrations, PAPER.md).

    from metaadapt import Client
    client = Client("127.0.0.1:50051")

Client (client.py): tasks, episodes, jobs (train_world_model, train_policy,
adapt, watch_job, cancel_job), models (fetch_policy, fetch_world_model,
watch_policy, read_states) and importance_weights. Recorder (recorder.py):
resumable recording of demonstrations. Agent (agent.py): the world-model
agent over the same C++ code the server runs. errors: one exception per
gRPC status code. metaadapt.v1: the API's generated messages and stubs.
metaadapt.gym: Gymnasium's CarRacing as a simulator client (metaadapt-gym).
"""

from metaadapt import errors
from metaadapt.agent import Agent
from metaadapt.client import Client, ImportanceWeights, JobResult, TlsOptions
from metaadapt.errors import MetaadaptError
from metaadapt.recorder import EpisodeProgress, Recorder, observation

__version__ = "0.1.0"

__all__ = [
    "Agent",
    "Client",
    "EpisodeProgress",
    "ImportanceWeights",
    "JobResult",
    "MetaadaptError",
    "Recorder",
    "TlsOptions",
    "errors",
    "observation",
]
