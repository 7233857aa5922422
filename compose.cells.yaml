# Written by `lap compose a b` from compose.yaml:
# do not edit, write it again. Compose v2 (2.20 or later), like compose.yaml.
# Cells a, b side by side on one router (zenohd) and one skill library
# (library, lap/library): every other service of compose.yaml once per cell, named
# <service>-<cell>, with LAP_CELL=<cell> (keys lap/<cell>/...) and the cell's own
# volumes data-<cell> and recordings-<cell>.
#
#   docker compose -f compose.cells.yaml up -d --wait
#   docker compose -f compose.cells.yaml run --rm demo-a   # the demo in cell a
#   docker compose -f compose.cells.yaml cp robot-sim-a:/recordings ./recordings/a
#   docker compose -f compose.cells.yaml run --rm demo-a lap skills publish NAME   # to the library
name: lap-cells
services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    network_mode: host
    command:
    - -c
    - /etc/lap/zenoh-router.json5
    volumes:
    - ./config/zenoh-router.json5:/etc/lap/zenoh-router.json5:ro
    healthcheck:
      test:
      - CMD-SHELL
      - netstat -tlnp 2>/dev/null | grep -q ':7447 .*/zenohd'
      interval: 2s
      timeout: 5s
      retries: 5
      start_period: 10s
    restart: unless-stopped
  library:
    image: lap:0.1.0
    build:
      context: .
      args:
        BASE_IMAGE: ${LAP_BASE_IMAGE:-python:3.11-slim-bookworm}
    network_mode: host
    environment:
      LAP_ZENOH_CONNECT: tcp/127.0.0.1:7447
      LAP_DATA_DIR: /data
    volumes:
    - library:/data
    depends_on:
      zenohd:
        condition: service_healthy
    restart: unless-stopped
    command:
    - python
    - -m
    - services.library
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - library
  session-a:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: a
    volumes:
    - data-a:/data
    - recordings-a:/recordings
    - cache:/cache
    depends_on: []
    restart: 'no'
    command:
    - lap
    - session
    - --write
    - /recordings/SESSION
  robot-sim-a:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: a
    volumes:
    - data-a:/data
    - recordings-a:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-a:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.robot_sim
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - robot-sim
  speech-a:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: a
    volumes:
    - data-a:/data
    - recordings-a:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-a:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.speech
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - speech
  learning-a:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: a
    volumes:
    - data-a:/data
    - recordings-a:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-a:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.learning
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - learning
  executor-a:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: a
    volumes:
    - data-a:/data
    - recordings-a:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-a:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.executor
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - executor
  demo-a:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: a
    volumes:
    - data-a:/data
    - recordings-a:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-a:
        condition: service_completed_successfully
      robot-sim-a:
        condition: service_healthy
      speech-a:
        condition: service_healthy
      learning-a:
        condition: service_healthy
      executor-a:
        condition: service_healthy
    restart: 'no'
    profiles:
    - demo
    command:
    - lap
    - demo
    - --out
    - /recordings/demo
  session-b:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: b
    volumes:
    - data-b:/data
    - recordings-b:/recordings
    - cache:/cache
    depends_on: []
    restart: 'no'
    command:
    - lap
    - session
    - --write
    - /recordings/SESSION
  robot-sim-b:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: b
    volumes:
    - data-b:/data
    - recordings-b:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-b:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.robot_sim
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - robot-sim
  speech-b:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: b
    volumes:
    - data-b:/data
    - recordings-b:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-b:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.speech
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - speech
  learning-b:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: b
    volumes:
    - data-b:/data
    - recordings-b:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-b:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.learning
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - learning
  executor-b:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: b
    volumes:
    - data-b:/data
    - recordings-b:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-b:
        condition: service_completed_successfully
    restart: unless-stopped
    command:
    - python
    - -m
    - services.executor
    healthcheck:
      interval: 10s
      timeout: 20s
      retries: 3
      start_period: 240s
      test:
      - CMD
      - lap
      - health
      - executor
  demo-b:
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
      LAP_VOSK_CACHE: /cache/vosk
      LAP_CELL: b
    volumes:
    - data-b:/data
    - recordings-b:/recordings
    - cache:/cache
    depends_on:
      zenohd:
        condition: service_healthy
      session-b:
        condition: service_completed_successfully
      robot-sim-b:
        condition: service_healthy
      speech-b:
        condition: service_healthy
      learning-b:
        condition: service_healthy
      executor-b:
        condition: service_healthy
    restart: 'no'
    profiles:
    - demo
    command:
    - lap
    - demo
    - --out
    - /recordings/demo
volumes:
  cache: {}
  library: {}
  data-a: {}
  recordings-a: {}
  data-b: {}
  recordings-b: {}
