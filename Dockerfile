# syntax=docker/dockerfile:1
#
# gcs-guidance image: the guidance service (`gcs-guidance`), the SITL stub (`gcs-sitl`) and the
# obstacle tool (`gcs-obstacles`) in one image. compose.yaml runs it twice (sitl, guidance)
# next to a Mosquitto broker; see docs/docker.md.
#
#   docker build -t gcs-guidance .        (DOCKER_BUILDKIT=0 with the legacy builder)
#   docker run --rm gcs-guidance gcs-sitl --help
#
# The base is pinned by tag (Python 3.11, the project's minimum). For reproducible builds pin
# the digest too: FROM python:3.11-slim@sha256:<digest>.

# ---- build: install the package and its dependencies into a virtual environment ----------
FROM python:3.11-slim AS build

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src

# The dependencies first, from pyproject.toml alone, so a change to the code or the README
# reuses this layer (the slow one: about 40 s of downloads) instead of reinstalling them.
# A non-editable install without extras: no matplotlib (the [plot] extra; nothing in the
# image plots). Every dependency ships manylinux wheels, so no compiler is needed. No pip
# cache (--no-cache-dir) and no bytecode yet (--no-compile): see below.
COPY pyproject.toml ./
RUN python -m venv /opt/venv \
    && python -c "import subprocess, tomllib; \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
subprocess.run(['/opt/venv/bin/pip', 'install', '--no-cache-dir', '--no-compile', *deps], \
               check=True)"

# What the three commands never load, removed from the venv (only /opt/venv reaches the
# runtime stage, so these layers cost nothing there):
# - numpy's and scipy's own test suites;
# - pymavlink's generated dialects other than ardupilotmega (the one both sides speak) and
#   the ones it is built on, and lxml, which only pymavlink's code generator and its
#   DataFlash-log parameter docs import.
RUN find /opt/venv/lib/python3*/site-packages/numpy /opt/venv/lib/python3*/site-packages/scipy \
         -depth -type d -name tests -exec rm -rf {} + \
    && find /opt/venv/lib/python3*/site-packages/pymavlink/dialects -mindepth 2 -maxdepth 2 \
         -type f -name '*.*' ! -name '__init__.py' ! -name 'ardupilotmega.*' \
         ! -name 'common.*' ! -name 'minimal.*' ! -name 'standard.*' -delete \
    && /opt/venv/bin/pip uninstall --yes lxml

# The package itself (pyproject.toml reads README.md as the long description and ships
# LICENSE); .dockerignore keeps everything else out of the build context. Then pip and
# setuptools leave the venv: nothing is installed at run time.
COPY README.md LICENSE ./
COPY gcs_guidance/ gcs_guidance/
COPY sitl/ sitl/
COPY virtual_obstacles/ virtual_obstacles/
COPY mavsign/ mavsign/
COPY mavcommon/ mavcommon/
RUN /opt/venv/bin/pip install --no-cache-dir --no-compile --no-deps . \
    && /opt/venv/bin/pip uninstall --yes pip setuptools

# Bytecode only for what the commands import (the venv is read-only for the runtime user, and
# the service, the SITL and the health check start Python processes): importing every module
# of the five packages writes the .pyc of each module they and their dependencies load at
# import time, not of all of scipy. It also proves the image imports without matplotlib,
# lxml and the dialects left out. gcs_guidance.testing is the pytest plugin: it needs the
# [test] extra, which the image does not install.
RUN /opt/venv/bin/python -c "import importlib, pkgutil; \
[importlib.import_module(m.name) for p in ('gcs_guidance', 'sitl', 'virtual_obstacles', 'mavsign', 'mavcommon') \
 for m in pkgutil.walk_packages(importlib.import_module(p).__path__, p + '.') \
 if not m.name.endswith('__main__') and not m.name.startswith('gcs_guidance.testing')]" \
    && /opt/venv/bin/gcs-guidance --version \
    && /opt/venv/bin/gcs-sitl --version \
    && /opt/venv/bin/gcs-obstacles --version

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
    PYTHONDONTWRITEBYTECODE=1

USER 10001:10001
WORKDIR /home/gcs

# MAVLink from the autopilot (or gcs-sitl) arrives here with the default command below.
EXPOSE 14550/udp

# Healthy while the service rewrites its status file (every second; stale after 10 s). The
# default command and compose's guidance service both write it to this path; compose turns
# the check off for the sitl service, which writes no status file. `health` imports neither
# numpy nor the planner, so the check costs a fraction of a second every 10 s.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 \
    CMD ["gcs-guidance", "health", "--status-file", "/tmp/gcs-status.json"]

# Default: the guidance service waiting for an autopilot on UDP 14550, no broker. Override
# the command to run gcs-sitl, gcs-obstacles or 'gcs-guidance sim'.
CMD ["gcs-guidance", "run", "--connect", "udpin:0.0.0.0:14550", "--scenario", "flight-test", \
     "--status-file", "/tmp/gcs-status.json"]
