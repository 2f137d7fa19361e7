# LADY GPU image: CUDA runtime, PyTorch with CUDA, the project with its `gpu` extra
# (flash-linear-attention Triton kernels).
#
#   DOCKER_BUILDKIT=1 docker build -f docker/Dockerfile -t lady:gpu .   # uses docker/Dockerfile.dockerignore
#   docker run --gpus all --shm-size 16g -v /data:/data -v $PWD/outputs:/workspace/lady/outputs lady:gpu \
#       python -m lady.train experiment=navsim_paper data.cache_dir=/data/navsim_cache trainer.devices=8
#
# See docs/training.md for multi-GPU and SLURM use.
ARG CUDA_IMAGE=nvidia/cuda:12.4.1-cudnn-runtime-ubuntu22.04
FROM ${CUDA_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    LADY_KERNELS=auto

RUN apt-get update && apt-get install -y --no-install-recommends \
        python3.11 python3.11-venv python3.11-dev python3-pip git build-essential \
    && rm -rf /var/lib/apt/lists/*

RUN python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# PyTorch built for the image's CUDA first, so the project's `torch>=...` is already satisfied. Pinned:
# 2.6.0 / 0.21.0 is the newest pair the cu124 index provides (change the three together).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu124
ARG TORCH_VERSION=2.6.0
ARG TORCHVISION_VERSION=0.21.0
RUN pip install --upgrade pip \
    && pip install --index-url ${TORCH_INDEX} torch==${TORCH_VERSION} torchvision==${TORCHVISION_VERSION}

WORKDIR /workspace/lady
# Dependencies before sources: a code change does not re-install the world.
COPY pyproject.toml README.md ./
COPY src/lady/__init__.py src/lady/__init__.py
RUN pip install -e ".[gpu]"
COPY . .
RUN pip install -e ".[gpu]" --no-deps

# Configs ship inside the package (src/lady/conf/); data and outputs go under the checkout
# (/workspace/lady/outputs: mount it to keep runs).
# Smoke test: the FLA kernels import and LADY_KERNELS=fla selects them (auto would fall back silently).
RUN LADY_KERNELS=fla python docker/smoke_test.py
CMD ["python", "-m", "lady.train", "--help"]
