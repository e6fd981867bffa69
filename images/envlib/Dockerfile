# syntax=docker/dockerfile:1
# The image of one environment library: its own Python, its own packages, and the LDM env server as the
# entrypoint, listening on TCP (the Kubernetes sidecar that env factories reach through LDM_ENV_SERVER).
#
#   docker build -f images/envlib/Dockerfile \
#     --build-arg PYTHON_VERSION=3.8 --build-arg PACKAGES="gym==0.26.2 numpy<2" \
#     --build-arg API=gym26 -t ldm-envlib-legacy-gym26 .
#
# Only the two portable files of the server are copied (standard library + numpy; no ldm_core import).
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim

ARG PACKAGES="gymnasium>=1.0"
ARG API=gymnasium
ARG IMPORTS=""
ARG PORT=5555

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    LDM_ENV_API=${API} LDM_ENV_IMPORTS=${IMPORTS} LDM_ENV_PORT=${PORT}

# set -f: extras such as gymnasium[box2d] must not be globbed by the shell
RUN set -f; pip install numpy ${PACKAGES}

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin envlib
COPY --chown=root:root --chmod=0444 ldm_core/envs/server.py ldm_core/envs/protocol.py /opt/ldm-envlib/
USER 10001:10001
WORKDIR /home/envlib
EXPOSE ${PORT}

# Binds the pod-local loopback by default (a sidecar shares its pod's network namespace); set
# LDM_ENV_HOST=0.0.0.0 only to serve other pods through a Service.
ENTRYPOINT ["/bin/sh", "-c", "exec python /opt/ldm-envlib/server.py --listen tcp://${LDM_ENV_HOST:-127.0.0.1}:${LDM_ENV_PORT}"]
