# syntax=docker/dockerfile:1
#
# gcs-guidance image: the guidance service (`gcs-guidance`), the SITL stub (`gcs-sitl`) and the
# obstacle tool (`gcs-obstacles`) in one image. compose.yaml runs it twice (sitl, guidance)
# next to a Mosquitto broker; see docs/docker.md.
#
#   docker build -t gcs-guidance .
#   docker run --rm gcs-guidance gcs-sitl --help
#
# The base is pinned by tag (Python 3.11, the project's minimum). For reproducible builds pin
# the digest too: FROM python:3.11-slim@sha256:<digest>.

# ---- build: install the package and its dependencies into a virtual environment ----------
FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
# Only what the wheel needs (pyproject.toml reads README.md as the long description);
# .dockerignore keeps everything else out of the build context.
COPY pyproject.toml README.md ./
COPY gcs_guidance/ gcs_guidance/
COPY sitl/ sitl/
COPY virtual_obstacles/ virtual_obstacles/

# A non-editable install: the venv holds the package, so /src is not needed at run time.
# Every dependency ships manylinux wheels, so no compiler is needed. No pip cache is kept
# (--no-cache-dir); the installer itself is removed from the venv. The bytecode pip compiles
# stays on purpose: the venv is read-only for the runtime user, and the health check starts
# a Python process every few seconds.
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --compile . \
    && /opt/venv/bin/pip uninstall --yes pip setuptools

# ---- runtime ------------------------------------------------------------------------------
FROM python:3.11-slim

LABEL org.opencontainers.image.title="gcs-guidance" \
      org.opencontainers.image.description="Ground-station vision-based obstacle avoidance for fixed-wing MAVs over MAVLink, with a MAVLink SITL stub" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="MIT"

# A fixed, unprivileged uid/gid so bind mounts (e.g. a --tlog directory) can be chowned to it.
RUN groupadd --gid 10001 gcs \
    && useradd --uid 10001 --gid gcs --no-log-init --create-home \
       --home-dir /home/gcs --shell /usr/sbin/nologin gcs

COPY --from=build /opt/venv /opt/venv

ENV PATH="/opt/venv/bin:${PATH}" \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib

USER 10001:10001
WORKDIR /home/gcs

# MAVLink from the autopilot (or gcs-sitl) arrives here with the default command below.
EXPOSE 14550/udp

# Healthy while the service rewrites its status file (every second; stale after 10 s). The
# default command and compose's guidance service both write it to this path; compose turns
# the check off for the sitl service, which writes no status file.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["gcs-guidance", "health", "--status-file", "/tmp/gcs-status.json"]

# Default: the guidance service waiting for an autopilot on UDP 14550, no broker. Override
# the command to run gcs-sitl, gcs-obstacles or 'gcs-guidance sim'.
CMD ["gcs-guidance", "run", "--connect", "udpin:0.0.0.0:14550", "--scenario", "flight-test", \
     "--status-file", "/tmp/gcs-status.json"]
