# LAP on Docker: the Zenoh router (zenohd) and one container per service.
# Needs Docker Compose v2 (`docker compose`, 2.20 or later): the top-level `name:` and the
# healthcheck conditions below are v2's; Debian's docker-compose 1.29 refuses this file.
#
#   docker compose up -d --wait               # router + services + library, returns once all are healthy
#   LAP_BASE_IMAGE=IMAGE docker compose up -d --build   # build on another base image
#   docker compose run --rm demo              # the eight-figure experiment (profile "demo")
#   docker compose logs -f robot-sim
#
# Healthy means answering: each service's healthcheck is `lap health <name>` (its status
# query, lap/<cell>/status/<name>, through the router: cell default here; the library's is
# lap/library/status/library), and the router's
# is that this container's zenohd holds the listening socket on 7447 (with host networking,
# another stack's router started first on 7447 would otherwise serve ours: zenohd then
# cannot bind, and the stack stops at the router instead of attaching to the stranger).
# Every service waits for a healthy router, the demo for healthy services.
#
# One recording per lifetime of the stack: the one-shot `session` service writes a fresh
# session id to /recordings/SESSION when the stack starts, before any service starts; each
# service reads it (LAP_SESSION_FILE), holds it while it runs, and records to
# /recordings/<session>/<service>.rrd. A later `up`, a `run --rm demo` or a crashed
# service's restart keeps the id while any service of the stack still runs; `down` then
# `up` starts a new one. LAP_SESSION=ID docker compose up -d picks the id.
# Live: LAP_RERUN_CONNECT=rerun+http://127.0.0.1:9876/proxy docker compose up -d streams
# every service to the Rerun viewer on the host (start it first: `rerun --bind 127.0.0.1`).
#
# One cell, `default`, and the skill library (`library`, lap/library: shared by every cell).
# Several cells on one router: compose.cells.yaml (cells a and b), which `lap compose a b`
# writes from this file (the router and the library once, every other service once per cell).
#
# Host networking: every container talks to zenohd on tcp/127.0.0.1:7447 and nothing
# listens beyond loopback (the router's configuration binds 127.0.0.1 only, and
# multicast scouting is off). It is also the only networking available where the
# engine runs with --bridge=none.
name: lap

x-lap: &lap
  image: lap:0.1.0
  build:
    context: .
    args:
      BASE_IMAGE: ${LAP_BASE_IMAGE:-python:3.11-slim-bookworm}
  network_mode: host
  environment:
    LAP_ZENOH_CONNECT: tcp/127.0.0.1:7447
    LAP_SESSION: ${LAP_SESSION:-}
    LAP_SESSION_FILE: /recordings/SESSION
    LAP_RERUN_CONNECT: ${LAP_RERUN_CONNECT:-}
    LAP_DATA_DIR: /data
    LAP_RECORDINGS_DIR: /recordings
    LAP_VOSK_CACHE: /cache/vosk  # speech's grammar-restricted model, built once per volume
  volumes:
    - data:/data
    - recordings:/recordings
    - cache:/cache
  depends_on: &after-session
    zenohd:
      condition: service_healthy
    session:
      condition: service_completed_successfully
  restart: unless-stopped

# A service is healthy when it answers its status query. The first check runs `interval`
# after the start; failures in the first `start_period` (numba compiles, speech builds its
# grammar on a first start) do not count.
x-health: &health
  interval: 10s
  timeout: 20s
  retries: 3
  start_period: 240s

services:
  zenohd:
    image: eclipse/zenoh:1.10.2  # the same Zenoh release as the pinned Python binding
    network_mode: host
    command: ["-c", "/etc/lap/zenoh-router.json5"]
    volumes:
      - ./config/zenoh-router.json5:/etc/lap/zenoh-router.json5:ro
    # healthy when this container's zenohd owns the listener on 7447 (busybox netstat -p
    # names only the processes this container can see; a stranger's shows as "-")
    healthcheck:
      test: ["CMD-SHELL", "netstat -tlnp 2>/dev/null | grep -q ':7447 .*/zenohd'"]
      interval: 2s
      timeout: 5s
      retries: 5
      start_period: 10s
    restart: unless-stopped

  # a fresh session id for this run of the stack (LAP_SESSION if given), then it exits
  session:
    <<: *lap
    depends_on: []
    restart: "no"
    command: ["lap", "session", "--write", "/recordings/SESSION"]

  robot-sim:
    <<: *lap
    command: ["python", "-m", "services.robot_sim"]
    healthcheck:
      <<: *health
      test: ["CMD", "lap", "health", "robot-sim"]

  speech:
    <<: *lap
    command: ["python", "-m", "services.speech"]
    healthcheck:
      <<: *health
      test: ["CMD", "lap", "health", "speech"]

  learning:
    <<: *lap
    command: ["python", "-m", "services.learning"]
    healthcheck:
      <<: *health
      test: ["CMD", "lap", "health", "learning"]

  executor:
    <<: *lap
    command: ["python", "-m", "services.executor"]
    healthcheck:
      <<: *health
      test: ["CMD", "lap", "health", "executor"]

  # The skill library shared by every cell (lap/library, outside the cells; `lap skills
  # publish/fetch/library` reach it through a cell's learning service). One per factory,
  # like the router: compose.cells.yaml has it once. Its releases are in its own volume
  # (/data/library in `library`), no cell's data; it records nothing, so it needs no session.
  library:
    <<: *lap
    environment:
      LAP_ZENOH_CONNECT: tcp/127.0.0.1:7447
      LAP_DATA_DIR: /data
    volumes:
      - library:/data
    depends_on:
      zenohd:
        condition: service_healthy
    command: ["python", "-m", "services.library"]
    healthcheck:
      <<: *health
      test: ["CMD", "lap", "health", "library"]  # asks lap/library/status/library

  # `docker compose run --rm demo`: the experiment against the services above
  # (robot-sim then runs in real time: add LAP_SIM_FAST=1 and LAP_SIM_MAX_RATE=8 to
  # its environment to run it fast, as the local `lap demo` does).
  demo:
    <<: *lap
    profiles: ["demo"]
    restart: "no"
    depends_on:
      <<: *after-session
      robot-sim:
        condition: service_healthy
      speech:
        condition: service_healthy
      learning:
        condition: service_healthy
      executor:
        condition: service_healthy
    # LAP_ZENOH_CONNECT (set above) says where the services are: the demo waits for them
    # (--wait) and fails with a message if they do not answer; it never starts its own.
    command: ["lap", "demo", "--out", "/recordings/demo"]

volumes:
  data: {}
  recordings: {}
  cache: {}
  library: {}
