# The UAV side image: the agent, the userspace relay and the tc sidecars (uavedge without CasADi).
#
# Built by scripts/build-images (offline: --build-arg PIP_NO_INDEX=1, every package from wheelhouse/), or by
# `docker compose build` from the checkout after scripts/build-images has filled wheelhouse/.
# BASE: any Debian-based image with Python 3.11 and its venv module; the tc sidecars need iproute2, which
# the debootstrapped uavedge-base:bookworm has and which is installed here from apt where it is missing.
ARG BASE=python:3.11-slim

FROM ${BASE} AS build
LABEL org.uavedge.image=uav-build
# Set to 1 for an offline build: pip then reads only the wheelhouse.
ARG PIP_NO_INDEX
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_FIND_LINKS=/wheels
COPY wheelhouse/ /wheels/
RUN python3 -m venv /opt/uavedge \
 && /opt/uavedge/bin/pip install uavedge \
 && /opt/uavedge/bin/python -c "import uav_agent, netem_profiles, uavedge" \
 && ! /opt/uavedge/bin/python -c "import casadi" 2>/dev/null \
 && rm -rf /opt/uavedge/lib/python3.11/site-packages/pip /opt/uavedge/lib/python3.11/site-packages/pip-* \
           /opt/uavedge/lib/python3.11/site-packages/setuptools* /opt/uavedge/bin/pip*

FROM ${BASE}
LABEL org.uavedge.image=uav
RUN command -v tc >/dev/null 2>&1 || { apt-get update && apt-get install -y --no-install-recommends iproute2 \
    && rm -rf /var/lib/apt/lists/*; }
COPY --from=build /opt/uavedge /opt/uavedge
COPY docker/*.sh docker/*.py /opt/uavedge/docker/
ENV PATH=/opt/uavedge/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
CMD ["uavedge", "--help"]
