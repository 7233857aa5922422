# LAP on Docker: the Zenoh router (zenohd) and one container per service.
#
#   docker compose up -d                      # router + services
#   docker compose run --rm demo              # the eight-figure experiment (profile "demo")
#   docker compose logs -f robot-sim
#
# One recording per run of the stack: the one-shot `session` service writes a fresh
# session id to /recordings/SESSION at every `docker compose up`, before any service
# starts; each service reads it (LAP_SESSION_FILE) and records to
# /recordings/<session>/<service>.rrd. LAP_SESSION=ID docker compose up -d picks the id.
# Live: LAP_RERUN_CONNECT=rerun+http://127.0.0.1:9876/proxy docker compose up -d streams
# every service to the Rerun viewer on the host (start it first: `rerun --bind 127.0.0.1`).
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
      BASE_IMAGE: python:3.11-slim-bookworm
  network_mode: host
  environment:
    LAP_ZENOH_CONNECT: tcp/127.0.0.1:7447
    LAP_SESSION: ${LAP_SESSION:-}
    LAP_SESSION_FILE: /recordings/SESSION
    LAP_RERUN_CONNECT: ${LAP_RERUN_CONNECT:-}
    LAP_DATA_DIR: /data
    LAP_RECORDINGS_DIR: /recordings
  volumes:
    - data:/data
    - recordings:/recordings
  depends_on: &after-session
    zenohd:
      condition: service_started
    session:
      condition: service_completed_successfully
  restart: unless-stopped

services:
  zenohd:
    image: eclipse/zenoh:1.10.2  # the same Zenoh release as the pinned Python binding
    network_mode: host
    command: ["-c", "/etc/lap/zenoh-router.json5"]
    volumes:
      - ./config/zenoh-router.json5:/etc/lap/zenoh-router.json5:ro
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

  speech:
    <<: *lap
    command: ["python", "-m", "services.speech"]

  learning:
    <<: *lap
    command: ["python", "-m", "services.learning"]

  executor:
    <<: *lap
    command: ["python", "-m", "services.executor"]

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
        condition: service_started
      speech:
        condition: service_started
      learning:
        condition: service_started
      executor:
        condition: service_started
    command: ["lap", "demo", "--out", "/recordings/demo"]

volumes:
  data: {}
  recordings: {}
