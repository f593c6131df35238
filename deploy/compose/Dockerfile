# The one trulyppo image: every Ray node (head, actor workers, the learner's node), the job
# submitter and the standalone `trulyppo actor` run from it. Why one image and not two:
# deploy/README.md ("Images").
#
#   docker build -f deploy/compose/Dockerfile -t trulyppo:0.1.0 .      (context: the repo root)
#
# Entry points: `ray start ...` (head / worker nodes), `ray job submit -- trulyppo train ...`
# (the learner), `trulyppo actor ...` (an actor outside Ray). No ENTRYPOINT: compose and KubeRay
# give the full command.
#
# Two stages: `build` creates the virtualenv /opt/trulyppo; the final stage is a fresh copy of
# the same slim base plus that virtualenv and a non-root user. Every dependency is installed
# from a binary wheel (--only-binary=:all:), so neither stage needs a compiler; the final one has
# no pip cache, no build directory and no source tree.

# Pinned by exact patch version (python:3.11-slim-bookworm moves); pin the digest too with
#   docker build --build-arg PYTHON_IMAGE=python:3.11.13-slim-bookworm@sha256:<digest> ...
# (`docker buildx imagetools inspect python:3.11.13-slim-bookworm` prints it).
ARG PYTHON_IMAGE=python:3.11.13-slim-bookworm

# ------------------------------------------------------------------------------------- build
FROM ${PYTHON_IMAGE} AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MUJOCO_GL=disable

RUN python -m venv /opt/trulyppo
ENV PATH=/opt/trulyppo/bin:$PATH

# The CPU build of torch, from PyTorch's CPU index and pinned exactly like pyproject.toml
# (tests/deploy checks the two pins agree): the default torch wheel is the multi-GB CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# Only what the package build needs (see .dockerignore): metadata, the library, the services.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY src/ src/
COPY services/actor/trulyppo_actor/ services/actor/trulyppo_actor/
COPY services/learner/trulyppo_learner/ services/learner/trulyppo_learner/

# The package and its pinned dependencies (torch==2.13.0 is already satisfied by the CPU build).
RUN pip install --only-binary=:all: . \
    && trulyppo --version \
    && python -c "import trulyppo_actor.actor, trulyppo_learner.distributed, zenoh, ray, mujoco"

# ----------------------------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE} AS runtime

LABEL org.opencontainers.image.title="trulyppo" \
      org.opencontainers.image.description="Truly PPO actor-learner service: Ray nodes, learner and actors" \
      org.opencontainers.image.licenses="MIT"

# A fixed uid/gid so named volumes and Kubernetes fsGroup agree (10001: no clash with host users).
# /data/runs and /data/checkpoints exist and belong to it, so a fresh named volume mounted there
# starts out writable by it.
RUN groupadd --system --gid 10001 trulyppo \
    && useradd --system --uid 10001 --gid trulyppo --home-dir /home/trulyppo --create-home \
       --shell /usr/sbin/nologin trulyppo \
    && mkdir -p /data/runs /data/checkpoints \
    && chown -R trulyppo:trulyppo /data

COPY --from=build /opt/trulyppo /opt/trulyppo

ENV PATH=/opt/trulyppo/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    MUJOCO_GL=disable \
    RAY_USAGE_STATS_ENABLED=0

USER trulyppo:trulyppo
WORKDIR /data

# 6379 Ray GCS, 8265 Ray dashboard + job API, 9464 learner /metrics (documentation only:
# nothing is published unless compose/Kubernetes says so).
EXPOSE 6379 8265 9464

CMD ["trulyppo", "--help"]
