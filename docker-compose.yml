# Generated from deploy/topology.py by `agentic-exec up --write-compose docker-compose.yml`;
# do not edit by hand (tests/unit/test_topology.py checks this file against the topology).
#   API_TOKEN=... WORKERS=8 docker compose up --build
# A CUDA image: BASE_IMAGE=<CUDA image with Python 3.11> TORCH_INDEX=https://download.pytorch.org/whl/cu126
name: agentic-exec
services:
  action-server:
    image: ${IMAGE:-agentic-exec:latest}
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
    command:
    - serve
    - --backend
    - scripted
    - --host
    - 0.0.0.0
    - --port
    - '50051'
    healthcheck:
      test:
      - CMD
      - agentic-exec
      - health
      - 127.0.0.1:50051
      - --service
      - agentic_exec.v1.ActionServer
      interval: 5s
      timeout: 10s
      retries: 12
      start_period: 60s
    environment:
      AGENTIC_EXEC_API_TOKEN: ${API_TOKEN:?set API_TOKEN, the token of every gRPC and REST call in this deployment}
    restart: unless-stopped
    stop_grace_period: 30s
  trainer:
    image: ${IMAGE:-agentic-exec:latest}
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
    command:
    - trainer
    - --host
    - 0.0.0.0
    - --port
    - '50053'
    - --checkpoint-dir
    - checkpoints/trainer
    - --task-id
    - libero_spatial/0
    - --privileged-dim
    - '30'
    healthcheck:
      test:
      - CMD
      - agentic-exec
      - health
      - 127.0.0.1:50053
      - --service
      - agentic_exec.v1.Trainer
      interval: 5s
      timeout: 10s
      retries: 12
      start_period: 60s
    volumes:
    - checkpoints:/app/checkpoints
    environment:
      AGENTIC_EXEC_API_TOKEN: ${API_TOKEN:?set API_TOKEN, the token of every gRPC and REST call in this deployment}
    restart: unless-stopped
    stop_grace_period: 30s
  supervisor:
    image: ${IMAGE:-agentic-exec:latest}
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
    command:
    - supervise
    - --host
    - 0.0.0.0
    - --port
    - '50052'
    - --rest-port
    - '8052'
    - --references
    - references
    - --checkpoint-dir
    - checkpoints
    - --policy
    - always-execute
    - --trainer
    - trainer:50053
    healthcheck:
      test:
      - CMD
      - agentic-exec
      - health
      - 127.0.0.1:50052
      - --service
      - agentic_exec.v1.Supervisor
      interval: 5s
      timeout: 10s
      retries: 12
      start_period: 60s
    depends_on:
      trainer:
        condition: service_healthy
    ports:
    - 8052:8052
    volumes:
    - references:/app/references
    - checkpoints:/app/checkpoints
    environment:
      AGENTIC_EXEC_API_TOKEN: ${API_TOKEN:?set API_TOKEN, the token of every gRPC and REST call in this deployment}
    restart: unless-stopped
    stop_grace_period: 30s
  sim-worker:
    image: ${IMAGE:-agentic-exec:latest}
    build:
      context: .
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
        TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
    command:
    - worker
    - --policy-server
    - action-server:50051
    - --supervisor-server
    - supervisor:50052
    - --suite
    - libero_spatial
    - --tasks
    - '0'
    - --run-dir
    - runs/workers
    - --explore
    depends_on:
      action-server:
        condition: service_healthy
      supervisor:
        condition: service_healthy
    volumes:
    - runs:/app/runs
    environment:
      AGENTIC_EXEC_API_TOKEN: ${API_TOKEN:?set API_TOKEN, the token of every gRPC and REST call in this deployment}
    deploy:
      replicas: ${WORKERS:-2}
    restart: unless-stopped
    stop_grace_period: 30s
volumes:
  runs: {}
  references: {}
  checkpoints: {}
