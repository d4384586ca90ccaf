# One image for every service of docker-compose.yml (action server, supervisor, trainer, sim
# workers); the service's command picks the role (the entry point is `agentic-exec`).
#
#   docker build -t agentic-exec .                                    # CPU torch (default)
#   docker build -t agentic-exec:cuda \
#     --build-arg BASE_IMAGE=<a CUDA runtime image with Python 3.11> \
#     --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG TORCH_SPEC=torch==2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

# MuJoCo loads an OpenGL/EGL library even when nothing is rendered.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libegl1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 MUJOCO_GL=egl
WORKDIR /app

# torch first, from the chosen index: a plain `pip install torch` pulls a multi-GB CUDA build.
RUN pip install --index-url "${TORCH_INDEX}" "${TORCH_SPEC}"

COPY pyproject.toml README.md ./
COPY agentic_exec ./agentic_exec
COPY services ./services
COPY sim_worker ./sim_worker
COPY trainer ./trainer
COPY experiments ./experiments
COPY deploy ./deploy
RUN pip install ".[sim]"

# The services run as an unprivileged user: a compromised service holds no root in its container,
# and the code (root-owned) is read-only to it. The named volumes of docker-compose.yml mount on
# the directories below; a new named volume takes over their owner, so the user can write them.
RUN useradd --uid 10001 --user-group --create-home agentic \
 && mkdir -p runs references checkpoints \
 && chown agentic:agentic runs references checkpoints
USER agentic
# robosuite's numba cache: site-packages is not the user's to write, so the cache lives in its home,
# filled here, as that user, once.
ENV NUMBA_CACHE_DIR=/home/agentic/.cache/numba
RUN python -m sim_worker.warmup
ENTRYPOINT ["agentic-exec"]
CMD ["--help"]
