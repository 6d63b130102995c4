# One image for every process of the stack, the router included (compose.yaml picks the command).
#
# BASE: any Debian-like image with Python 3.11+ (the ecosystem's python:3.11-slim by default). Where no image
# registry is reachable, tt/compose_smoke.py makes one from Debian's packages with debootstrap and passes it
# here, with PIP_ARGS="--no-index --find-links /deps" and the wheels in the context's wheels/ folder, so that
# the build needs no network inside. Nothing secret is in the image: credentials come at run time (compose
# secrets under /run/secrets).
#
# Layers from the slowest-changing up: the dependencies (rebuilt only when pyproject.toml or the wheels
# change), then the project itself as one small wheel.
ARG BASE=python:3.11-slim

FROM ${BASE} AS deps
ARG PIP_ARGS=""
# `wheel[s]`: the folder's wheels land next to pyproject.toml when it exists; the build works without it.
COPY pyproject.toml wheel[s] /deps/
# A virtual environment, so the same steps work on the Debian-made base (no pip of its own) and on the
# Python image.
RUN python3 -c "import tomllib; d = tomllib.load(open('/deps/pyproject.toml', 'rb')); \
open('/deps/requirements.txt', 'w').write('\n'.join(d['project']['dependencies']))" \
    && python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir ${PIP_ARGS} -r /deps/requirements.txt

FROM deps AS project
ARG PIP_ARGS=""
COPY pyproject.toml README.md /src/
COPY interfaces /src/interfaces
COPY runtime /src/runtime
COPY services /src/services
COPY sim_bridge /src/sim_bridge
COPY tt /src/tt
RUN /opt/venv/bin/pip wheel --no-cache-dir --no-deps ${PIP_ARGS} --wheel-dir /dist /src

FROM ${BASE}
# Offscreen rendering (EGL/Mesa) for sim_bridge's cameras and OpenMP for Pinocchio; the Debian-made base
# already has them (no network needed), the Python image gets them from its apt sources.
RUN for lib in libEGL.so.1 libGL.so.1 libgomp.so.1; do ldconfig -p | grep -q "$lib" || missing=1; done; \
    if [ -n "$missing" ]; then \
        apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libegl-mesa0 \
        libgl1-mesa-dri libgomp1 && rm -rf /var/lib/apt/lists/*; \
    fi
COPY --from=deps /opt/venv /opt/venv
COPY --from=project /dist /dist
RUN /opt/venv/bin/pip install --no-cache-dir --no-deps --no-index /dist/*.whl && rm -rf /dist
WORKDIR /app
COPY configs configs
ENV PATH=/opt/venv/bin:$PATH MUJOCO_GL=egl PYTHONUNBUFFERED=1
CMD ["tt", "--help"]
