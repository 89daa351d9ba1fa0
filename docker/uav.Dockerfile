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
# The services run as uavedge, uid/gid 10001, as the edge's do. The tc sidecars too: tc carries the file
# capability cap_net_admin (what `setcap cap_net_admin+ep` writes: the security.capability xattr, revision 2,
# effective), which a process gets only where the container's bounding set has NET_ADMIN (cap_add in compose).
RUN groupadd --gid 10001 uavedge \
 && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin \
        uavedge \
 && mkdir -p /shared /runs && chown 10001:10001 /shared /runs \
 && python3 -c "import os, shutil, struct; os.setxattr(os.path.realpath(shutil.which('tc')), \
        'security.capability', struct.pack('<5I', 0x02000001, 1 << 12, 0, 0, 0))"
COPY --from=build /opt/uavedge /opt/uavedge
COPY docker/*.sh docker/*.py /opt/uavedge/docker/
ENV PATH=/opt/uavedge/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 HOME=/tmp
USER 10001:10001
CMD ["uavedge", "--help"]
