# The edge service image: NMPC on CasADi (uavedge[edge]).
#
# Built by scripts/build-images (offline: --build-arg PIP_NO_INDEX=1, every package from wheelhouse/), or by
# `docker compose build` from the checkout after scripts/build-images has filled wheelhouse/.
# BASE: any Debian-based image with Python 3.11 and its venv module (an official python:3.11-slim, or the
# uavedge-base:bookworm that scripts/build-images makes with debootstrap where nothing can be pulled).
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
LABEL org.uavedge.image=edge-build
# Set to 1 for an offline build: pip then reads only the wheelhouse.
ARG PIP_NO_INDEX
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_FIND_LINKS=/wheels
COPY wheelhouse/ /wheels/
RUN python3 -m venv /opt/uavedge \
 && /opt/uavedge/bin/pip install "uavedge[edge]" \
 && /opt/uavedge/bin/python -c "import casadi, edge_service, uavedge" \
 && rm -rf /opt/uavedge/lib/python3.11/site-packages/pip /opt/uavedge/lib/python3.11/site-packages/pip-* \
           /opt/uavedge/lib/python3.11/site-packages/setuptools* /opt/uavedge/bin/pip*

FROM ${BASE}
LABEL org.uavedge.image=edge
# The service runs as uavedge, uid/gid 10001 (what deploy/k8s forces; numeric in USER, so that Kubernetes'
# runAsNonRoot can check it). It writes nothing but the shared volume and the runs folder that compose hands it.
RUN groupadd --gid 10001 uavedge \
 && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin \
        uavedge \
 && mkdir -p /shared /runs && chown 10001:10001 /shared /runs
COPY --from=build /opt/uavedge /opt/uavedge
COPY docker/*.sh docker/*.py /opt/uavedge/docker/
# The NMPC's compiled RTI step, built on the host by scripts/build-images (`uavedge edge build-cache --casadi-dir
# /opt/uavedge/lib/python3.11/site-packages/casadi`): the image has no C compiler. An empty folder means the edge
# runs on CasADi's SX path and says so ("mpc_backend": "sx").
COPY build/mpc-cache/ /opt/uavedge/cache/mpc/
ENV PATH=/opt/uavedge/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 HOME=/tmp \
    UAVEDGE_CACHE_DIR=/opt/uavedge/cache/mpc
USER 10001:10001
CMD ["uavedge", "edge", "serve", "--help"]
