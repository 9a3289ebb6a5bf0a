# The arl images, from one multi-stage Dockerfile (see docs/deploy.md):
#
#   docker build -f deploy/Dockerfile --target actor   -t arl-actor   .   # actors and the router: no torch
#   docker build -f deploy/Dockerfile --target learner -t arl-learner .   # learners and the coordinator
#
# deploy/compose.yaml builds both. Build arguments:
#   TORCH_INDEX_URL  a pip index to take torch from, e.g. your CPU-only wheel index (the default
#                    package index serves the CUDA build, ~4 GB with its libraries; it runs on CPUs too)
#
# Layers go from what changes least to what changes most: the virtual environment and the requirements
# (read from pyproject.toml; the layer is reused while the requirements themselves are unchanged), torch,
# then the source. Nothing secret is baked in: Zenoh credentials and certificates are mounted at run time.
# Written for the legacy builder too (no BuildKit-only syntax).

# --- the requirements, read from pyproject.toml ------------------------------------------------------
FROM python:3.11-slim AS requirements
COPY pyproject.toml /src/pyproject.toml
RUN python -c 'import tomllib; p = tomllib.load(open("/src/pyproject.toml", "rb"))["project"]; \
open("/src/actor.txt", "w").write("\n".join(p["dependencies"]) + "\n"); \
open("/src/learner.txt", "w").write("\n".join(p["optional-dependencies"]["learner"]) + "\n")'

# --- what every image has: a user, a virtual environment with the actor's requirements ---------------
FROM python:3.11-slim AS base
ENV PATH=/opt/venv/bin:$PATH \
    VIRTUAL_ENV=/opt/venv \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# The service user arl (uid and gid 10001). Services write a run into runs/<run_id>/ relative to /app:
# mount a volume on /app/runs (compose does); the folder is the user's, so a new named volume is too.
RUN groupadd --system --gid 10001 arl \
    && useradd --system --uid 10001 --gid arl --home-dir /app --no-create-home --shell /usr/sbin/nologin arl \
    && mkdir -p /app/runs \
    && chown arl:arl /app/runs \
    && python -m venv /opt/venv
COPY --from=requirements /src/actor.txt /tmp/requirements/actor.txt
RUN pip install -r /tmp/requirements/actor.txt
WORKDIR /app
# Stopped with SIGTERM, every service flushes, checkpoints and closes its session.
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=10s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "-m", "services.healthcheck", "--timeout", "5"]

# --- the actor image (also runs the router): numpy policies, no torch --------------------------------
FROM base AS actor
# common/, services/, configs/ and pyproject.toml: .dockerignore lets nothing else into the context.
COPY . /app/
RUN python -m compileall -q /app/common /app/services \
    && printf '#!/bin/sh\nexec python -m common.cli "$@"\n' >/usr/local/bin/arl && chmod 755 /usr/local/bin/arl \
    && python -c 'import services.actor.loop, sys; assert "torch" not in sys.modules'
USER arl
CMD ["python", "-m", "services.actor", "--help"]

# --- the learner image (learners and the coordinator): the actor's plus torch ------------------------
FROM base AS learner
ARG TORCH_INDEX_URL=
COPY --from=requirements /src/learner.txt /tmp/requirements/learner.txt
# torch alone from TORCH_INDEX_URL (a CPU wheel index serves torch, not the rest), then the rest.
RUN grep -E '^torch([^a-z]|$)' /tmp/requirements/learner.txt > /tmp/requirements/torch.txt \
    && pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} -r /tmp/requirements/torch.txt \
    && pip install -r /tmp/requirements/learner.txt
# common/, services/, configs/ and pyproject.toml: .dockerignore lets nothing else into the context.
COPY . /app/
RUN python -m compileall -q /app/common /app/services \
    && printf '#!/bin/sh\nexec python -m common.cli "$@"\n' >/usr/local/bin/arl && chmod 755 /usr/local/bin/arl \
    && python -c 'import torch, services.learner_loop'
USER arl
CMD ["python", "-m", "services.learner_protagonist", "--help"]
