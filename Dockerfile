# syntax=docker/dockerfile:1
# The online service only: FastAPI + ONNX Runtime, no PyTorch, the committed model inside.
#   docker build -t vts-forecast .
#   docker run --rm -p 127.0.0.1:8000:8000 vts-forecast      # embedded SQLite + in-process store
# Configuration comes from VTS_* variables at run time (docs/operations.md); no secret is baked in.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: a virtual environment with the base dependencies of pyproject.toml only -------------
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
COPY pyproject.toml ./
RUN python -m venv /opt/venv \
 && python -c "import tomllib; deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; open('requirements.txt', 'w').write('\n'.join(deps) + '\n')" \
 && /opt/venv/bin/pip install --requirement requirements.txt \
 && /opt/venv/bin/python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"

# --- runtime: slim Python, the venv, the service code, migrations and model; non-root ----------
FROM ${PYTHON_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
RUN groupadd --system --gid 10001 vts \
 && useradd --system --uid 10001 --gid vts --home-dir /app --no-create-home --shell /usr/sbin/nologin vts
WORKDIR /app
COPY --from=build /opt/venv /opt/venv
COPY service/ ./service/
COPY alembic/ ./alembic/
COPY alembic.ini ./
COPY models/ ./models/
RUN mkdir -p /app/var && chown vts:vts /app/var
VOLUME ["/app/var"]
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"]
CMD ["python", "-m", "service.cli", "serve", "--host", "0.0.0.0", "--port", "8000"]
