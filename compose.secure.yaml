# LAP on Docker with access control: zenohd admits only LAP's users, each container
# authenticates as its own Zenoh user with only its own password, and every Zenoh user gets
# only its flows (lap_common/bus/security.py). Compose v2, like compose.yaml.
#
#   lap secure init --out ./secrets --library   # once: dictionary, passwords, zenohd.json5 (0600)
#   export LAP_SECRETS_DIR=$PWD/secrets LAP_UID=$(id -u) LAP_GID=$(id -g)
#   docker compose -f compose.yaml -f compose.secure.yaml up -d
#   docker compose -f compose.yaml -f compose.secure.yaml run --rm demo
#
# The credentials stay on the host (never in the image or the repository): each container
# gets only the files it needs, read-only, at /run/lap-secrets/ (the path zenohd.json5
# names). zenohd reads the generated configuration (the repository's router settings +
# access control + the dictionary) and runs without its REST plugin, which would bypass
# the access control.
#
# One role, one secret (issue 17, V6): every LAP container runs as the same non-root OS
# user, the owner of the secrets files (their mode is 0600, so that user must be their
# owner: LAP_UID:LAP_GID), and each container has only its own password file mounted;
# containers do not share a process namespace, so none can read another's password from
# the other's memory or environment either. Set the owner before `up`:
#   export LAP_UID=$(id -u) LAP_GID=$(id -g)      # the user that ran lap secure init
# LAP_UID=0 would run them as root: as root on the host, hand the files to the image's
# user instead: chown -R 10001:10001 secrets; export LAP_UID=10001 LAP_GID=10001
# A missing variable stops compose before anything starts, with the hint after `:?`.
name: lap

x-lap-user: &lap-user "${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}"

services:
  zenohd:
    command: ["-c", "/run/lap-secrets/zenohd.json5", "--rest-http-port", "none"]
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/zenohd.json5:/run/lap-secrets/zenohd.json5:ro
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/users.txt:/run/lap-secrets/users.txt:ro

  session:  # writes the session id only: no Zenoh, no secret
    user: *lap-user

  robot-sim:
    user: *lap-user
    environment:
      LAP_ZENOH_USER: robot-sim
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/robot-sim.password
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/robot-sim.password:/run/lap-secrets/robot-sim.password:ro

  speech:
    user: *lap-user
    environment:
      LAP_ZENOH_USER: speech
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/speech.password
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/speech.password:/run/lap-secrets/speech.password:ro

  learning:
    user: *lap-user
    environment:
      LAP_ZENOH_USER: learning
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/learning.password
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/learning.password:/run/lap-secrets/learning.password:ro

  executor:
    user: *lap-user
    environment:
      LAP_ZENOH_USER: executor
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/executor.password
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/executor.password:/run/lap-secrets/executor.password:ro

  library:  # the skill library's own user, made by `lap secure init --library`
    user: *lap-user
    environment:
      LAP_ZENOH_USER: library
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/library.password
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/library.password:/run/lap-secrets/library.password:ro

  demo:
    user: *lap-user
    environment:
      LAP_ZENOH_USER: operator
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/operator.password
    volumes:
      - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/operator.password:/run/lap-secrets/operator.password:ro
