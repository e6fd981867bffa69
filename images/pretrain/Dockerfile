# CUDA image for PretrainJobs (Kubeflow PyTorchJob replicas run `torchrun /app/jobs/pretrain.py`).
# Build from the repository root:  docker build -f images/pretrain/Dockerfile -t ldm-pretrain .
FROM pytorch/pytorch:2.5.1-cuda12.4-cudnn9-runtime
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 HOME=/tmp
RUN useradd --uid 1000 --create-home --shell /usr/sbin/nologin ldm
WORKDIR /app
COPY pyproject.toml README.md ./
COPY ldm_core ./ldm_core
# torch comes from the base image; the rest of ldm_core's dependencies are installed here.
# box2d-py builds from source: the compilers live only inside this one layer.
RUN apt-get update && apt-get install -y --no-install-recommends build-essential swig \
    && pip install . \
    && apt-get purge -y build-essential swig && apt-get autoremove -y \
    && rm -rf /var/lib/apt/lists/* /root/.cache
COPY jobs ./jobs
USER 1000
ENTRYPOINT []
CMD ["torchrun", "--help"]
