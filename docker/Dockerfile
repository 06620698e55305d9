# syntax=docker/dockerfile:1
#
# One image for every odvs process: a Vision Agent, the robot bridge, the simulated world and the
# Rerun hub. The role is the first argument or $ODVS_ROLE (docker/entrypoint.py,
# docs/deployment.md). Build from the repository root:
#
#   docker build -f docker/Dockerfile -t odvs:0.1.0 .
#   docker run --rm odvs:0.1.0 help                  # the roles and the ODVS_* variables
#   docker run --rm -e ODVS_AGENT__ID=va1 odvs:0.1.0 print agent   # the command line it would run
#
# Two stages: "build" makes a virtual environment with the project and its pinned dependencies
# (pyproject.toml pins the direct ones; docker/requirements.lock, made by docker/lock.py with
# pip-tools, pins every one with the sha256 of its files, checked at install); "runtime"
# copies only that environment onto a fresh slim base: no compiler, no wheel cache, no source tree.
# Every dependency ships a manylinux wheel for linux/amd64 and linux/arm64, so nothing is compiled.

ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

# --- build ----------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
RUN python -m venv /opt/venv
# The dependencies first, from the lock: this layer stays cached while only code changes.
COPY pyproject.toml README.md ./
COPY docker/requirements.lock docker/requirements.lock
RUN /opt/venv/bin/pip install --require-hashes --no-deps --requirement docker/requirements.lock
COPY agent/ agent/
COPY protocol/ protocol/
COPY simworld/ simworld/
COPY robot_bridge/ robot_bridge/
COPY worldmodel/ worldmodel/
COPY runtime/ runtime/
COPY viewer/ viewer/
COPY security/ security/
COPY harness/ harness/
RUN /opt/venv/bin/pip install --no-deps . \
    && /opt/venv/bin/pip check \
    && /opt/venv/bin/pip uninstall --yes setuptools wheel

# --- runtime --------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="odvs" \
      org.opencontainers.image.description="Omnidirectional Distributed Vision System: agent, bridge, world and hub in one image" \
      org.opencontainers.image.licenses="Apache-2.0"
# A fixed, unprivileged uid/gid, so files in the state volumes keep one owner across rebuilds.
ARG ODVS_UID=10001
RUN groupadd --system --gid "${ODVS_UID}" odvs \
    && useradd --system --uid "${ODVS_UID}" --gid odvs --home-dir /var/lib/odvs --shell /usr/sbin/nologin odvs \
    && mkdir -p /var/lib/odvs /etc/odvs /opt/odvs/share \
    && chown odvs:odvs /var/lib/odvs
COPY --from=build /opt/venv /opt/venv
COPY docs/first_agent_best.npz /opt/odvs/share/first_agent_best.npz
COPY docker/config/ /etc/odvs/
COPY --chmod=0755 docker/entrypoint.py /usr/local/bin/odvs-entrypoint
ENV PATH=/opt/venv/bin:${PATH} \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    ODVS_AGENT__STATE_DIR=/var/lib/odvs \
    ODVS_BRIDGE__STATE_DIR=/var/lib/odvs \
    ODVS_RUN_DIR=/tmp/odvs \
    NUMBA_CACHE_DIR=/var/lib/odvs/.cache/numba \
    MPLCONFIGDIR=/tmp/matplotlib
# Fail the build, not the first start, when an import or the hub's viewer binary cannot load here.
RUN odvs-agent --help > /dev/null \
    && odvs-bridge --help > /dev/null \
    && odvs-sim --help > /dev/null \
    && python -c "import zenoh, cv2, numba, rerun, gymnasium, matplotlib" \
    && "$(python -c 'import os, rerun_cli; print(os.path.join(os.path.dirname(rerun_cli.__file__), "rerun"))')" --version \
    && odvs-entrypoint help > /dev/null
USER ${ODVS_UID}:${ODVS_UID}
WORKDIR /var/lib/odvs
# 7447: Zenoh (every process listens on tcp/0.0.0.0:7447 in its own container); 9876 and 9090: the hub.
EXPOSE 7447/tcp 9876/tcp 9090/tcp
# Healthy = the process is alive and its Zenoh port accepts TCP (the hub: its gRPC and web ports);
# a Zenoh client that does not listen: it holds a TCP link to its router (docker/entrypoint.py).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 CMD ["odvs-entrypoint", "health"]
ENTRYPOINT ["odvs-entrypoint"]
CMD ["help"]
