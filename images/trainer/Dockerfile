# CPU trainer for work units (jobs/trial.py, jobs/refpolicy.py, jobs/probe.py, jobs/evaluate.py): SB3 on CPU.
# Build from the repository root:  docker build -f images/trainer/Dockerfile -t ldm-trainer .
FROM python:3.11.11-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 HOME=/tmp
# CPU-only torch wheel first (a small layer compared with the CUDA build).
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==2.5.1" \
    && useradd --uid 1000 --create-home --shell /usr/sbin/nologin ldm
WORKDIR /app
COPY pyproject.toml README.md ./
COPY ldm_core ./ldm_core
# box2d-py builds from source: the compilers live only inside this one layer.
RUN apt-get update && apt-get install -y --no-install-recommends build-essential swig \
    && pip install . \
    && apt-get purge -y build-essential swig && apt-get autoremove -y \
    && rm -rf /var/lib/apt/lists/* /root/.cache
COPY jobs ./jobs
USER 1000
ENTRYPOINT []
CMD ["python", "-c", "print('run a work unit: python /app/jobs/<unit>.py --resource <json>')"]
