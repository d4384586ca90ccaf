"""The committed docker-compose.yml is the topology's (deploy/topology.py), and every
command in it is a real `agentic-exec` invocation."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from agentic_exec.cli import build_parser, main
from deploy.topology import COMPOSE, TOKEN_ENVIRONMENT, Placement, TopologyConfig, compose_dict, services

ROOT = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_the_committed_compose_file_is_generated_from_the_topology():
    assert _compose() == compose_dict(), "regenerate: agentic-exec up --write-compose docker-compose.yml"


def test_every_command_and_probe_is_a_real_cli_invocation():
    parser = build_parser()
    for name, service in _compose()["services"].items():
        parser.parse_args(service["command"])  # SystemExit (a test failure) on an unknown option
        if "healthcheck" in service:
            cmd, program, *probe = service["healthcheck"]["test"]
            assert (cmd, program) == ("CMD", "agentic-exec"), name
            assert parser.parse_args(probe).command == "health"
    batched = TopologyConfig(backend="diffusion", max_batch=8, batch_wait_ms=2.5)
    for cfg in (TopologyConfig(), TopologyConfig(training=False, max_steps=10), batched):
        for where in (COMPOSE, Placement()):
            for svc in services(cfg, where):
                parser.parse_args(list(svc.command))


def test_the_action_servers_batching_options_reach_its_command():
    default = services(TopologyConfig(), COMPOSE)[0].command
    assert "--max-batch" not in default and "--batch-wait-ms" not in default  # the server's own defaults
    serve = list(services(TopologyConfig(max_batch=8, batch_wait_ms=2.5), COMPOSE)[0].command)
    assert serve[serve.index("--max-batch") + 1] == "8" and serve[serve.index("--batch-wait-ms") + 1] == "2.5"


def test_compose_shape_workers_scale_and_wait_for_healthy_peers():
    compose = _compose()
    svcs = compose["services"]
    assert set(svcs) == {"action-server", "supervisor", "trainer", "sim-worker"}
    assert svcs["sim-worker"]["deploy"]["replicas"] == "${WORKERS:-2}"
    assert "container_name" not in svcs["sim-worker"] and "hostname" not in svcs["sim-worker"]
    assert svcs["sim-worker"]["depends_on"] == {
        "action-server": {"condition": "service_healthy"},
        "supervisor": {"condition": "service_healthy"},
    }
    assert svcs["supervisor"]["depends_on"] == {"trainer": {"condition": "service_healthy"}}
    assert set(compose["volumes"]) == {"runs", "references", "checkpoints"}
    images = {s["image"] for s in svcs.values()}
    assert len(images) == 1 and all(s["build"]["context"] == "." for s in svcs.values())
    # One token for the deployment, required by every server and sent by every client (workers too):
    # compose refuses to start without API_TOKEN.
    for name, service in svcs.items():
        assert service["environment"] == {"AGENTIC_EXEC_API_TOKEN": TOKEN_ENVIRONMENT["AGENTIC_EXEC_API_TOKEN"]}
        assert "${API_TOKEN:?" in service["environment"]["AGENTIC_EXEC_API_TOKEN"], name
    # Only the supervisor's REST API and live page reach the host; the gRPC ports stay on the compose network.
    assert {name: s.get("ports") for name, s in svcs.items() if "ports" in s} == {"supervisor": ["8052:8052"]}
    published = compose_dict(TopologyConfig(publish_grpc=True))["services"]
    assert published["action-server"]["ports"] == ["50051:50051"]
    assert published["supervisor"]["ports"] == ["50052:50052", "8052:8052"]
    # Local processes bind loopback: no token needed (one set in the environment is still used).
    assert all(not svc.environment for svc in services(TopologyConfig(), Placement()))


def test_check_compose_tells_a_drifted_file(tmp_path, capsys):
    assert main(["up", "--check-compose", str(ROOT / "docker-compose.yml")]) == 0
    drifted = _compose()
    drifted["services"]["action-server"]["command"][-1] = "1"
    (tmp_path / "c.yml").write_text(yaml.safe_dump(drifted))
    assert main(["up", "--check-compose", str(tmp_path / "c.yml")]) == 1
    assert "differs" in capsys.readouterr().out


def test_the_swarm_stack_file_drops_what_swarm_ignores(tmp_path):
    assert main(["up", "--write-stack", str(tmp_path / "stack.yml")]) == 0
    stack = yaml.safe_load((tmp_path / "stack.yml").read_text())
    for name, service in stack["services"].items():
        assert not {"build", "depends_on", "restart"} & set(service), name
        assert service["deploy"]["restart_policy"]["condition"] == "any"
        assert service["command"] == _compose()["services"][name]["command"]
    assert "name" not in stack and stack["services"]["sim-worker"]["deploy"]["replicas"] == "${WORKERS:-2}"


def test_bad_topology_settings_are_one_line(capsys):
    assert main(["up", "--workers", "0", "--write-compose", "/dev/null"]) == 2
    assert "workers must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["health", "127.0.0.1:1", "--timeout", "0.5", "--quiet"]])
def test_health_of_nothing_listening_is_exit_1(argv):
    assert main(argv) == 1


def _trainer_arg(cfg: TopologyConfig, flag: str) -> str:
    (trainer,) = (s for s in services(cfg, Placement()) if s.name == "trainer")
    return trainer.command[trainer.command.index(flag) + 1]


def test_the_trainer_takes_the_critic_input_the_workers_send():
    from sim_worker.critic import CRITIC_DIM

    # As `agentic-exec train` sizes it: the task-independent critic vector (LiberoEnv.critic_state).
    assert int(_trainer_arg(TopologyConfig(), "--privileged-dim")) == CRITIC_DIM > 0
    assert _compose()["services"]["trainer"]["command"][-1] == str(CRITIC_DIM)
    assert _trainer_arg(TopologyConfig(privileged_dim=12), "--privileged-dim") == "12"


def test_one_trainer_takes_every_task_and_a_bad_selection_is_one_line(capsys):
    from sim_worker.critic import CRITIC_DIM

    assert TopologyConfig(tasks="0-9").critic_dim() == TopologyConfig(suite="libero_10", tasks="3").critic_dim()
    assert TopologyConfig(tasks="all").critic_dim() == CRITIC_DIM
    assert main(["up", "--tasks", "0-12", "--write-compose", "/dev/null"]) == 2
    err = capsys.readouterr().err
    assert "tasks are 0-9" in err and len(err.strip().splitlines()) == 1


def test_the_image_runs_as_an_unprivileged_user():
    lines = [line.split() for line in (ROOT / "Dockerfile").read_text().splitlines() if line and line[0].isupper()]
    users = [words[1] for words in lines if words[0] == "USER"]
    assert users and users[-1] not in ("root", "0"), users
    entry = next(i for i, words in enumerate(lines) if words[0] == "ENTRYPOINT")
    assert max(i for i, words in enumerate(lines) if words[0] == "USER") < entry
