# The LAP image: every service and the `lap` command line.
#   docker build -t lap:0.1.0 .                                   (default base)
#   docker build --build-arg BASE_IMAGE=python:3.11-slim-bookworm -t lap:0.1.0 .
#   LAP_BASE_IMAGE=IMAGE docker compose up -d --build              (compose passes it on)
# Any Debian bookworm image with Python >= 3.11 and pip will do as the base.
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# espeak-ng and sox synthesise and convert speech test audio; libportaudio2 is the
# microphone back-end of sounddevice.
RUN apt-get update \
    && apt-get install -y --no-install-recommends espeak-ng sox libportaudio2 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# The pinned dependencies first, from pyproject.toml alone: a change to LAP's own code
# (or to the README) rebuilds only the last layers (seconds), not the 400 MB of wheels.
COPY pyproject.toml ./
RUN python3 -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); \
print('\n'.join(d['build-system']['requires'] + d['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY README.md ./
COPY lap_common lap_common
COPY services services
COPY config config
COPY schemas schemas
RUN pip install --no-cache-dir --no-deps --no-build-isolation .

# A non-root user runs every container (compose.secure.yaml runs them as the owner of the
# secrets files instead, LAP_UID:LAP_GID). The volume mount points must be writable by
# either: sticky and world-writable, like /tmp (a new named volume copies this mode).
RUN useradd --system --uid 10001 --user-group --home-dir /home/lap --create-home lap \
    && mkdir -p /data /recordings /cache \
    && chmod 1777 /data /recordings /cache
ENV LAP_DATA_DIR=/data \
    LAP_RECORDINGS_DIR=/recordings \
    LAP_VOSK_CACHE=/cache/vosk \
    LAP_ZENOH_CONNECT=tcp/127.0.0.1:7447
VOLUME ["/data", "/recordings", "/cache"]
USER 10001:10001
CMD ["lap", "--help"]
