# Written by `lap compose a b --secure` from compose.secure.yaml:
# do not edit, write it again. Compose v2 (2.20 or later), like compose.yaml.
# Cells a, b side by side on one router (zenohd) and one skill library
# (library, lap/library): every other service of compose.yaml once per cell, named
# <service>-<cell>, with LAP_CELL=<cell> (keys lap/<cell>/...) and the cell's own
# volumes data-<cell> and recordings-<cell>.
#
#   docker compose -f compose.cells.yaml -f compose.cells.secure.yaml up -d --wait
#   docker compose -f compose.cells.yaml -f compose.cells.secure.yaml run --rm demo-a   # the demo in cell a
#   docker compose -f compose.cells.yaml -f compose.cells.secure.yaml cp robot-sim-a:/recordings ./recordings/a
#   docker compose -f compose.cells.yaml -f compose.cells.secure.yaml run --rm demo-a lap skills publish NAME   # to the library
#
# Users <role>@<cell>, each container with only its own password file. First:
#   for c in a b; do lap secure init --out ./secrets --cell $c --library; done
#   (--library: the library's user, library, in no cell; made once, then kept)
#   export LAP_SECRETS_DIR=$PWD/secrets LAP_UID=$(id -u) LAP_GID=$(id -g)
name: lap-cells
services:
  zenohd:
    command:
    - -c
    - /run/lap-secrets/zenohd.json5
    - --rest-http-port
    - none
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/zenohd.json5:/run/lap-secrets/zenohd.json5:ro
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/users.txt:/run/lap-secrets/users.txt:ro
  library:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: library
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/library.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/library.password:/run/lap-secrets/library.password:ro
  session-a:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
  robot-sim-a:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: robot-sim@a
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/robot-sim@a.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/robot-sim@a.password:/run/lap-secrets/robot-sim@a.password:ro
  speech-a:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: speech@a
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/speech@a.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/speech@a.password:/run/lap-secrets/speech@a.password:ro
  learning-a:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: learning@a
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/learning@a.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/learning@a.password:/run/lap-secrets/learning@a.password:ro
  executor-a:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: executor@a
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/executor@a.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/executor@a.password:/run/lap-secrets/executor@a.password:ro
  demo-a:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: operator@a
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/operator@a.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/operator@a.password:/run/lap-secrets/operator@a.password:ro
  session-b:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
  robot-sim-b:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: robot-sim@b
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/robot-sim@b.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/robot-sim@b.password:/run/lap-secrets/robot-sim@b.password:ro
  speech-b:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: speech@b
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/speech@b.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/speech@b.password:/run/lap-secrets/speech@b.password:ro
  learning-b:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: learning@b
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/learning@b.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/learning@b.password:/run/lap-secrets/learning@b.password:ro
  executor-b:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: executor@b
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/executor@b.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/executor@b.password:/run/lap-secrets/executor@b.password:ro
  demo-b:
    user: ${LAP_UID:?set LAP_UID to the owner of the secrets files (id -u)}:${LAP_GID:?set LAP_GID (id -g)}
    environment:
      LAP_ZENOH_USER: operator@b
      LAP_ZENOH_PASSWORD_FILE: /run/lap-secrets/operator@b.password
    volumes:
    - ${LAP_SECRETS_DIR:?run lap secure init --out DIR and set LAP_SECRETS_DIR=DIR}/operator@b.password:/run/lap-secrets/operator@b.password:ro
