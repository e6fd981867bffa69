# The LDM Kopf operator. Build from the repository root:  docker build -f images/operator/Dockerfile -t ldm-operator .
# Pinned base; only the operator's runtime needs (no torch, no envs): ldm_core is installed without deps.
FROM python:3.11.11-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PYTHONPATH=/app/operator
RUN pip install "kopf==1.45.2" "kubernetes==37.0.3" "pydantic==2.14.4" "pyyaml>=6" "boto3>=1.34" \
        "pyarrow>=15" "gymnasium>=1.0" "scipy>=1.11" "rich>=13" "typer>=0.12" \
    && useradd --uid 1000 --create-home --shell /usr/sbin/nologin ldm
WORKDIR /app
COPY pyproject.toml README.md ./
COPY ldm_core ./ldm_core
COPY operator/ldm_operator ./operator/ldm_operator
RUN pip install --no-deps .
USER 1000
EXPOSE 8080
ENTRYPOINT ["python", "-m", "ldm_operator"]
