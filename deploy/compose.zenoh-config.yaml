# Add to deploy/compose.yaml to give every service a folder of Zenoh config files and certificates,
# mounted read-only at /etc/arl/zenoh (TLS, authentication, access control; docs/deploy.md):
#
#   ARL_ZENOH_DIR=./zenoh ARL_ZENOH_PROTOCOL=tls \
#   ARL_ROUTER_ARGS="--zenoh-config /etc/arl/zenoh/router.json5" \
#   ARL_ARGS="--set service.zenoh.config_file=/etc/arl/zenoh/client.json5" \
#   docker compose -f deploy/compose.yaml -f deploy/compose.zenoh-config.yaml up
#
# ARL_ZENOH_DIR is relative to this file's folder (deploy/) unless absolute. Its files must be readable
# by the services' user (uid 10001). Nothing of it is baked into an image.

x-zenoh-dir: &zenoh-dir
  volumes:
    - ${ARL_ZENOH_DIR:?set ARL_ZENOH_DIR to the folder of Zenoh config files and certificates}:/etc/arl/zenoh:ro

services:
  router: *zenoh-dir
  coordinator: *zenoh-dir
  learner_protagonist: *zenoh-dir
  learner_adversary: *zenoh-dir
  actor: *zenoh-dir
