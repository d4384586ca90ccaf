"""The one description of a deployment: which services run, with which command, on which port,
how each is probed and what each waits for. `agentic-exec up` runs it as local processes;
`docker-compose.yml` is generated from it (`agentic-exec up --write-compose docker-compose.yml`)
and a test checks the committed file against it, so the two cannot drift.

Every command is an `agentic-exec` invocation (argument lists, without the program name); the
same commands run in the image (its entry point is `agentic-exec`) and as local processes. What
differs between the two is only where the peers are: `Placement` says how a service is bound
(0.0.0.0 in containers, 127.0.0.1 locally) and how a peer is reached (its service name in
compose, 127.0.0.1 locally) and on which ports.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

from agentic_exec.config import Config
from agentic_exec.contract import ALWAYS_EXECUTE, THRESHOLD

ACTION_SERVER_SERVICE = "agentic_exec.v1.ActionServer"
SUPERVISOR_SERVICE = "agentic_exec.v1.Supervisor"
TRAINER_SERVICE = "agentic_exec.v1.Trainer"

#: Named volumes and where every container mounts them (the image's working directory is /app).
VOLUMES = {"runs": "/app/runs", "references": "/app/references", "checkpoints": "/app/checkpoints"}

#: Beyond loopback, every service requires the deployment's token and every client sends it
#: (services.grpc_auth; the supervisor's REST API takes the same one); compose refuses to start
#: without API_TOKEN.
TOKEN_ENVIRONMENT = {
    "AGENTIC_EXEC_API_TOKEN": "${API_TOKEN:?set API_TOKEN, the token of every gRPC and REST call in this deployment}"
}


class TopologyConfig(Config):
    """What to deploy."""

    workers: int = 2
    """Simulation worker replicas (compose: ${WORKERS})."""
    suite: str = "libero_spatial"
    """LIBERO suite the workers run."""
    tasks: str = "0"
    """Task indices the workers run ('0-9', '0,3' or 'all'); one agentic policy is trained for all of them."""
    backend: str = "scripted"
    """Frozen policy backend of the action server."""
    max_batch: int | None = None
    """The action server's --max-batch (requests per batched backend call; 1: off); None: its default, the
    backend's own (8 for the Diffusion Policy, off for the scripted expert)."""
    batch_wait_ms: float | None = None
    """The action server's --batch-wait-ms (longest a batch waits for more requests); None: its default."""
    training: bool = True
    """A trainer, a supervisor that learns from it and exploring workers; False: evaluation with `policy`."""
    policy: str = THRESHOLD
    """The supervisor's agentic policy when not training."""
    max_steps: int | None = None
    """Step budget override for the workers (smoke runs); None: the suite's."""
    privileged_dim: int | None = None
    """Size of the trainer's critic input (the workers' privileged vector); None: the task-independent size
    `agentic-exec train` uses too (sim_worker.env.critic_dim)."""
    publish_grpc: bool = False
    """Also publish the gRPC ports of the action server and the supervisor on the host (compose `ports`), for
    workers outside the compose network; off: only the supervisor's REST API and live page are published."""

    def check(self) -> list[str]:
        problems = [f"workers must be >= 1, got {self.workers}"] if self.workers < 1 else []
        if self.max_batch is not None and self.max_batch < 0:
            problems.append(f"max_batch must be >= 0, got {self.max_batch}")
        if self.batch_wait_ms is not None and self.batch_wait_ms < 0:
            problems.append(f"batch_wait_ms must be >= 0, got {self.batch_wait_ms}")
        if self.privileged_dim is not None and self.privileged_dim < 0:
            problems.append(f"privileged_dim must be >= 0, got {self.privileged_dim}")
        from agentic_exec.suites import TaskSelectionError, parse_task_range

        try:
            parse_task_range(self.tasks)
        except TaskSelectionError as exc:
            problems.append(str(exc))
        return problems

    def critic_dim(self) -> int:
        """The trainer's critic input size: `privileged_dim`, else the workers' privileged vector size,
        the same for every task (sim_worker.env.critic_dim; no env is built)."""
        if self.privileged_dim is not None:
            return self.privileged_dim
        from sim_worker.env import critic_dim

        return critic_dim(self.suite)


@dataclass(frozen=True)
class Placement:
    """Where the services live: the interface they bind, how a peer is addressed, the ports."""

    bind: str = "127.0.0.1"
    #: service name -> host its peers use to reach it; None: `bind` for everyone.
    hosts: dict[str, str] | None = None
    ports: dict[str, int] = field(
        default_factory=lambda: {"action-server": 50051, "supervisor": 50052, "supervisor-rest": 8052, "trainer": 50053}
    )

    def address(self, service: str) -> str:
        host = (self.hosts or {}).get(service, self.bind if self.bind != "0.0.0.0" else "127.0.0.1")
        return f"{host}:{self.ports[service]}"


COMPOSE = Placement(
    bind="0.0.0.0", hosts={"action-server": "action-server", "supervisor": "supervisor", "trainer": "trainer"}
)


@dataclass(frozen=True)
class Service:
    """One service of the topology."""

    name: str
    #: `agentic-exec` arguments.
    command: tuple[str, ...]
    #: `agentic-exec` arguments of its readiness probe (run next to it); None: no probe (a worker).
    probe: tuple[str, ...] | None = None
    #: Services that must be healthy before it starts (compose: depends_on service_healthy).
    depends_on: tuple[str, ...] = ()
    #: Ports published to the host (compose `ports`).
    published: tuple[int, ...] = ()
    #: Named volumes it mounts.
    volumes: tuple[str, ...] = ()
    #: Environment variables (compose interpolation syntax allowed in values).
    environment: dict[str, str] = field(default_factory=dict)
    replicated: bool = False


def services(cfg: TopologyConfig, where: Placement) -> list[Service]:
    """The services in start order (each after the ones it depends on)."""
    p = where.ports
    env = dict(TOKEN_ENVIRONMENT) if where.bind != "127.0.0.1" else {}
    out = []
    serve = ["serve", "--backend", cfg.backend, "--host", where.bind, "--port", str(p["action-server"])]
    if cfg.max_batch is not None:
        serve += ["--max-batch", str(cfg.max_batch)]
    if cfg.batch_wait_ms is not None:
        serve += ["--batch-wait-ms", f"{cfg.batch_wait_ms:g}"]
    out.append(
        Service(
            "action-server",
            tuple(serve),
            probe=("health", f"127.0.0.1:{p['action-server']}", "--service", ACTION_SERVER_SERVICE),
            published=(p["action-server"],) if cfg.publish_grpc else (),
            environment=dict(env),
        )
    )
    supervise = [
        "supervise",
        "--host",
        where.bind,
        "--port",
        str(p["supervisor"]),
        "--rest-port",
        str(p["supervisor-rest"]),
        "--references",
        "references",
        "--checkpoint-dir",
        "checkpoints",
    ]
    depends = ()
    if cfg.training:
        out.append(
            Service(
                "trainer",
                (
                    "trainer",
                    "--host",
                    where.bind,
                    "--port",
                    str(p["trainer"]),
                    "--checkpoint-dir",
                    "checkpoints/trainer",
                    "--task-id",
                    f"{cfg.suite}/{cfg.tasks}",
                    # The critic's input: the privileged vector the exploring workers send.
                    "--privileged-dim",
                    str(cfg.critic_dim()),
                ),
                probe=("health", f"127.0.0.1:{p['trainer']}", "--service", TRAINER_SERVICE),
                volumes=("checkpoints",),
                environment=dict(env),
            )
        )
        supervise += ["--policy", ALWAYS_EXECUTE, "--trainer", where.address("trainer")]
        depends = ("trainer",)
    else:
        supervise += ["--policy", cfg.policy]
    out.append(
        Service(
            "supervisor",
            tuple(supervise),
            probe=("health", f"127.0.0.1:{p['supervisor']}", "--service", SUPERVISOR_SERVICE),
            depends_on=depends,
            # The REST API and live page, for people; the gRPC port only when asked.
            published=((p["supervisor"],) if cfg.publish_grpc else ()) + (p["supervisor-rest"],),
            volumes=("references", "checkpoints"),
            environment=dict(env),
        )
    )
    worker = [
        "worker",
        "--policy-server",
        where.address("action-server"),
        "--supervisor-server",
        where.address("supervisor"),
        "--suite",
        cfg.suite,
        "--tasks",
        cfg.tasks,
        "--run-dir",
        "runs/workers",
    ]
    if cfg.training:
        worker.append("--explore")
    if cfg.max_steps is not None:
        worker += ["--max-steps", str(cfg.max_steps)]
    out.append(
        Service(
            "sim-worker",
            tuple(worker),
            depends_on=("action-server", "supervisor"),
            volumes=("runs",),
            environment=dict(env),
            replicated=True,
        )
    )
    return out


def compose_dict(cfg: TopologyConfig | None = None) -> dict:
    """docker-compose.yml as a dict: one image built from the Dockerfile, healthchecks with
    `agentic-exec health`, depends_on service_healthy, named volumes, workers from ${WORKERS}."""
    cfg = cfg or TopologyConfig()
    build = {
        "context": ".",
        "args": {
            "BASE_IMAGE": "${BASE_IMAGE:-python:3.11-slim}",
            "TORCH_INDEX": "${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}",
        },
    }
    out: dict = {}
    for svc in services(cfg, COMPOSE):
        # A copy per service: shared objects would become YAML anchors.
        entry: dict = {
            "image": "${IMAGE:-agentic-exec:latest}",
            "build": copy.deepcopy(build),
            "command": list(svc.command),
        }
        if svc.probe is not None:
            entry["healthcheck"] = {
                "test": ["CMD", "agentic-exec", *svc.probe],
                "interval": "5s",
                "timeout": "10s",
                "retries": 12,
                "start_period": "60s",
            }
        if svc.depends_on:
            entry["depends_on"] = {name: {"condition": "service_healthy"} for name in svc.depends_on}
        if svc.published:
            entry["ports"] = [f"{port}:{port}" for port in svc.published]
        if svc.volumes:
            entry["volumes"] = [f"{name}:{VOLUMES[name]}" for name in svc.volumes]
        if svc.environment:
            entry["environment"] = dict(svc.environment)
        if svc.replicated:
            entry["deploy"] = {"replicas": f"${{WORKERS:-{cfg.workers}}}"}
        entry["restart"] = "unless-stopped"
        entry["stop_grace_period"] = "30s"
        out[svc.name] = entry
    return {"name": "agentic-exec", "services": out, "volumes": {name: {} for name in VOLUMES}}


def stack_dict(cfg: TopologyConfig | None = None) -> dict:
    """The compose file as a Swarm stack file (`docker stack deploy -c`): what Swarm ignores or
    older CLIs' version-3 schema refuses is left out (`name`, `build`, `depends_on`,
    `restart`); `deploy.restart_policy` restarts exited tasks instead. Every service waits for
    and reconnects to its peers on its own, so no start order is needed."""
    out = compose_dict(cfg)
    for entry in out["services"].values():
        for key in ("build", "depends_on", "restart"):
            entry.pop(key, None)
        entry["image"] = "${IMAGE:?set IMAGE to a pushed image}"
        entry.setdefault("deploy", {})["restart_policy"] = {"condition": "any", "delay": "5s"}
    return {"version": "3.8", "services": out["services"], "volumes": out["volumes"]}


HEADER = """\
# Generated from deploy/topology.py by `agentic-exec up --write-compose docker-compose.yml`;
# do not edit by hand (tests/unit/test_topology.py checks this file against the topology).
#   API_TOKEN=... WORKERS=8 docker compose up --build
# A CUDA image: BASE_IMAGE=<CUDA image with Python 3.11> TORCH_INDEX=https://download.pytorch.org/whl/cu126
"""


def compose_yaml(cfg: TopologyConfig | None = None, stack: bool = False) -> str:
    """docker-compose.yml (or, with `stack`, the Swarm stack file) as text."""
    import yaml

    if stack:
        header = "# Generated from deploy/topology.py by `agentic-exec up --write-stack`; do not edit by hand.\n"
        return header + yaml.safe_dump(stack_dict(cfg), sort_keys=False, width=120)
    return HEADER + yaml.safe_dump(compose_dict(cfg), sort_keys=False, width=120)
