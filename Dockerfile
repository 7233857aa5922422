# The LAP image: every service and the `lap` command line.
#   docker build -t lap:0.1.0 .                                   (default base)
#   docker build --build-arg BASE_IMAGE=python:3.11-slim-bookworm -t lap:0.1.0 .
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# espeak-ng and sox synthesise and convert speech test audio; libportaudio2 is the
# microphone back-end of sounddevice.
RUN apt-get update \
    && apt-get install -y --no-install-recommends espeak-ng sox libportaudio2 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY lap_common lap_common
COPY services services
COPY config config
COPY schemas schemas
RUN pip install --no-cache-dir .

# Data and recordings live in volumes (compose.yaml); credentials are never baked in.
# compose.secure.yaml runs the containers as a non-root user (LAP_UID:LAP_GID): the
# volume mount points must be writable by it (sticky, like /tmp).
RUN mkdir -p /data /recordings && chmod 1777 /data /recordings
ENV LAP_DATA_DIR=/data \
    LAP_RECORDINGS_DIR=/recordings \
    LAP_ZENOH_CONNECT=tcp/127.0.0.1:7447
VOLUME ["/data", "/recordings"]
CMD ["lap", "--help"]
