# One image for every process of the stack (compose.yaml picks the command).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libglvnd0 \
    libegl-mesa0 libgl1-mesa-dri && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY interfaces interfaces
COPY services services
COPY sim_bridge sim_bridge
COPY runtime runtime
COPY tt tt
COPY configs configs
RUN pip install --no-cache-dir .
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
CMD ["tt", "--help"]
