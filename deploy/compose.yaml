# The whole arl system on one Docker host (docs/deploy.md):
#
#   docker compose -p arl -f deploy/compose.yaml up --build           # configs/maze.yaml, 2 actors
#   ARL_CONFIG=configs/smoke.yaml docker compose -p arl -f deploy/compose.yaml up --scale actor=4
#
# A Zenoh router, the coordinator, the two learners and the actors, all clients of the router (Docker
# carries no multicast, so every service connects to tcp/router:7447 explicitly). The router's port is
# published on the host, so actors on other machines can join the run. When the run is over every service
# exits and `up` returns; the run's files (metrics, checkpoints, evaluations, figures, summary.json) are in
# the named volume `runs`, under runs/<service.run_id>/ (see docs/deploy.md to copy them out).
#
# Secure by default: every process authenticates to the router as its role, and the router enforces the
# run's access-control list (docs/reliability.md). The credentials are files mounted read-only from
# ARL_CREDENTIALS_DIR (default deploy/credentials), made once by (docs/deploy.md):
#
#   docker run --rm --user 0 -v "$PWD/deploy/credentials:/out" arl-actor:latest arl credentials /out --owner 10001
#
# ARL_ARGS="--set service.insecure=true" runs open instead (no authentication, no access control).
#
# Settings (environment variables, or a deploy/.env file: compose reads it beside this file):
#   ARL_CONFIG        the run's config, a path inside the images (default configs/maze.yaml; every
#                     file of configs/ is in the images)
#   ARL_ARGS          more arguments for every service and the router, the same for all, e.g.
#                     "--set arl.iterations=10 --set service.envs_per_actor=2"
#   ARL_ACTORS        actors when --scale is not given (default 2)
#   ARL_ROUTER_PORT   host port the router is published on (default 7447)
#   ARL_ROUTER_ARGS   more arguments for the router only, e.g. "--zenoh-config /etc/arl/zenoh/router.json5"
#   ARL_ZENOH_PROTOCOL  tcp (default) or tls: how the services reach the router (TLS: docs/deploy.md)
#   ARL_CREDENTIALS_DIR the folder of credentials (default ./credentials, i.e. deploy/credentials),
#                     mounted read-only at /etc/arl/credentials in every service
#   ARL_ACTOR_IMAGE   image of the actors and the router (default arl-actor:latest)
#   ARL_LEARNER_IMAGE image of the learners and the coordinator (default arl-learner:latest)
#   TORCH_INDEX_URL   build argument: a pip index to take torch from (e.g. your CPU-only wheel index)
#
# Works with `docker compose` (v2), `docker-compose` (v1.27 and later) and `docker stack deploy`
# (which ignores `build`, `restart` and `depends_on`, and uses `deploy` instead).

x-actor-image: &actor-image
  image: ${ARL_ACTOR_IMAGE:-arl-actor:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    target: actor

x-learner-image: &learner-image
  image: ${ARL_LEARNER_IMAGE:-arl-learner:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    target: learner
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}

# Every service: a real init as PID 1 (it forwards SIGTERM, reaps children); restarted only when it
# failed, so a service that exits cleanly at the end of the run stays down. The services wait up to 60 s
# for the router (connect_timeout_ms; 10 s by default): nothing orders their start in a swarm, and a
# busy host may take longer than 10 s to start the router.
x-service: &service
  init: true
  volumes:
    - &credentials ${ARL_CREDENTIALS_DIR:-./credentials}:/etc/arl/credentials:ro
  restart: on-failure
  depends_on:
    - router
  stop_grace_period: 30s
  deploy:
    restart_policy:
      condition: on-failure

services:
  router:
    <<: [*service, *actor-image]
    depends_on: []
    command: >-
      python -m services.router --listen ${ARL_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7447 --until-done
      --config ${ARL_CONFIG:-configs/maze.yaml} --set service.credentials=/etc/arl/credentials
      ${ARL_ARGS:-} ${ARL_ROUTER_ARGS:-}
    ports:
      # mode: host (swarm): published on the node that runs the router, without the routing mesh; clients
      # keep one long TCP connection to the router anyway.
      - target: 7447
        published: ${ARL_ROUTER_PORT:-7447}
        protocol: tcp
        mode: host
    stop_grace_period: 10s
    deploy:
      # Swarm: "router" resolves straight to the router's task (no virtual IP: that needs the kernel's
      # IPVS, which not every host has). Compose ignores this.
      endpoint_mode: dnsrr
      restart_policy:
        condition: on-failure

  coordinator:
    <<: [*service, *learner-image]
    command: >-
      python -m services.coordinator --config ${ARL_CONFIG:-configs/maze.yaml} --id coordinator
      --connect ${ARL_ZENOH_PROTOCOL:-tcp}/router:7447 --set service.zenoh.connect_timeout_ms=60000
      --set service.credentials=/etc/arl/credentials ${ARL_ARGS:-}
    volumes:
      - *credentials
      - runs:/app/runs

  learner_protagonist:
    <<: [*service, *learner-image]
    command: >-
      python -m services.learner_protagonist --config ${ARL_CONFIG:-configs/maze.yaml} --id learner_protagonist
      --connect ${ARL_ZENOH_PROTOCOL:-tcp}/router:7447 --set service.zenoh.connect_timeout_ms=60000
      --set service.credentials=/etc/arl/credentials ${ARL_ARGS:-}
    volumes:
      - *credentials
      - runs:/app/runs

  # Which learners a run has is common/roles.py (learners_for): the adversary's only with arl.adversary: sac.
  # In a run without it (random or no adversary) this container gets no data and leaves when the run is done.
  learner_adversary:
    <<: [*service, *learner-image]
    command: >-
      python -m services.learner_adversary --config ${ARL_CONFIG:-configs/maze.yaml} --id learner_adversary
      --connect ${ARL_ZENOH_PROTOCOL:-tcp}/router:7447 --set service.zenoh.connect_timeout_ms=60000
      --set service.credentials=/etc/arl/credentials ${ARL_ARGS:-}
    volumes:
      - *credentials
      - runs:/app/runs

  actor:
    <<: [*service, *actor-image]
    # No --id: each actor is actor-<container hostname>-<pid>, unique however many run.
    command: >-
      python -m services.actor --config ${ARL_CONFIG:-configs/maze.yaml}
      --connect ${ARL_ZENOH_PROTOCOL:-tcp}/router:7447 --set service.zenoh.connect_timeout_ms=60000
      --set service.credentials=/etc/arl/credentials ${ARL_ARGS:-}
    deploy:
      replicas: ${ARL_ACTORS:-2}
      restart_policy:
        condition: on-failure

volumes:
  runs:
