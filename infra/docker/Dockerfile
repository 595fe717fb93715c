# The image every cluster runs (KubeRay pods, the Ray launcher's docker mode, SLURM via apptainer):
# the locked environment (uv.lock) on a CUDA base, the project code, Ray on PATH.
#   docker build -f infra/docker/Dockerfile -t <registry>/acot:$(git rev-parse --short HEAD) .
# The wheels in uv.lock bring their own CUDA libraries (torch's nvidia-* packages); the base image supplies
# the driver interface and EGL for headless MuJoCo rendering.
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04
FROM ${CUDA_IMAGE}

ARG UV_VERSION=0.13.15
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    UV_LINK_MODE=copy \
    UV_COMPILE_BYTECODE=1 \
    UV_PYTHON_DOWNLOADS=never \
    UV_PROJECT_ENVIRONMENT=/opt/acot/.venv \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    RAY_USAGE_STATS_ENABLED=0 \
    MLFLOW_DISABLE_TELEMETRY=true \
    DVC_NO_ANALYTICS=1

# Python 3.12 is Ubuntu 24.04's own; ffmpeg decodes the LeRobot videos; libegl / libgl for MuJoCo; git for
# the commit every MLflow run is tagged with; curl for uv's installer
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      python3.12 python3.12-venv ffmpeg libegl1 libgl1 libgles2 libglib2.0-0 git curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && curl -LsSf "https://astral.sh/uv/${UV_VERSION}/install.sh" | env UV_INSTALL_DIR=/usr/local/bin sh

WORKDIR /opt/acot
# Dependencies first (a layer that only changes with uv.lock), then the project itself
COPY pyproject.toml uv.lock README.md ./
RUN uv sync --frozen --no-dev --no-install-project --python /usr/bin/python3.12
COPY acot ./acot
COPY pipelines ./pipelines
COPY configs ./configs
COPY scripts ./scripts
COPY dvc.yaml params.yaml ./
RUN uv sync --frozen --no-dev --python /usr/bin/python3.12 \
 && /opt/acot/.venv/bin/acot --help > /dev/null

# `ray start`, `acot`, `python` of the locked environment; KubeRay's pods and `ray up` call them by name
ENV PATH=/opt/acot/.venv/bin:${PATH} \
    RAY_ENABLE_UV_RUN_RUNTIME_ENV=0
# Run directories, datasets, sweeps and MLflow artifacts live on the shared volume mounted here
VOLUME ["/shared"]
CMD ["acot", "--help"]
