# LAP on Docker with access control: zenohd admits only LAP's users, each container runs
# as its own user, and every user gets only its flows (lap_common/bus/security.py).
#
#   lap secure init --out ./secrets        # once: dictionary, passwords, zenohd.json5 (0600)
#   export LAP_SECRETS_DIR=$PWD/secrets
#   docker compose -f compose.yaml -f compose.secure.yaml up -d
#   docker compose -f compose.yaml -f compose.secure.yaml run --rm demo
#
# The credentials stay on the host (never in the image or the repository): each container
# gets only the files it needs, read-only, at /run/lap-secrets/ (the path zenohd.json5
# names). zenohd reads the generated configuration (the repository's router settings +
# access control + the dictionary) and runs without its REST plugin, which would bypass
# the access control.
name: lap

services:
  zenohd:
    command: ["-c", "/run/lap-secrets/zenohd.json5", "--rest-http-port", "none"]
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/zenohd.json5:/run/lap-secrets/zenohd.json5:ro
      - ${LAP_SECRETS_DIR:?}/users.txt:/run/lap-secrets/users.txt:ro

  robot-sim:
    environment:
      LAP_ZENOH_USER: robot-sim
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/robot-sim.password
    volumes:
      - ${LAP_SECRETS_DIR:?}/robot-sim.password:/run/lap-secrets/robot-sim.password:ro

  speech:
    environment:
      LAP_ZENOH_USER: speech
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/speech.password
    volumes:
      - ${LAP_SECRETS_DIR:?}/speech.password:/run/lap-secrets/speech.password:ro

  learning:
    environment:
      LAP_ZENOH_USER: learning
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/learning.password
    volumes:
      - ${LAP_SECRETS_DIR:?}/learning.password:/run/lap-secrets/learning.password:ro

  executor:
    environment:
      LAP_ZENOH_USER: executor
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/executor.password
    volumes:
      - ${LAP_SECRETS_DIR:?}/executor.password:/run/lap-secrets/executor.password:ro

  demo:
    environment:
      LAP_ZENOH_USER: operator
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/operator.password
    volumes:
      - ${LAP_SECRETS_DIR:?}/operator.password:/run/lap-secrets/operator.password:ro
