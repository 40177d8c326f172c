# ffsm service image: the ONNX policy runtime behind FastAPI/uvicorn (no torch, no gymnasium).
#
#   docker build -t ffsm-service .            # needs models/policy.onnx
#   docker run --rm -p 8000:8000 -e FFSM_API_TOKEN="$(openssl rand -hex 32)" ffsm-service
#
# Inside the container the server binds 0.0.0.0:8000 and refuses to start without FFSM_API_TOKEN.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY service/requirements.txt /build/requirements.txt
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir -r /build/requirements.txt

FROM ${PYTHON_IMAGE}
RUN groupadd --system --gid 10001 ffsm \
    && useradd --system --uid 10001 --gid ffsm --no-create-home --shell /usr/sbin/nologin ffsm
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
# Only the plant modules the runtime imports (not the env, the FMU or the URDF writer); the batched
# engine and the ranker's format for the dls-plan sessions' planner.
COPY plant/__init__.py plant/params.py plant/kernels.py plant/kinematics.py plant/dynamics.py plant/collision.py \
     plant/potential.py plant/controllers.py plant/observation.py plant/model_format.py plant/barrier.py \
     plant/domain.py plant/starts.py plant/batch.py plant/ranker_format.py plant/
COPY runtime/ runtime/
# The argument checks and the tables of the command line (stdlib only; runtime/cli.py imports them).
COPY ffsm/__init__.py ffsm/args.py ffsm/tables.py ffsm/
COPY service/ service/
COPY models/policy.onnx models/policy_paper_target.onnx models/path_ranker.onnx models/
ENV PATH="/opt/venv/bin:${PATH}" \
    PYTHONPATH=/app \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    FFSM_MODEL_PATH=/app/models/policy.onnx \
    FFSM_HOST=0.0.0.0 \
    FFSM_PORT=8000 \
    NUMBA_CACHE_DIR=/app/.numba_cache
# Compile the plant's kernels at build time into NUMBA_CACHE_DIR, owned by the service user (numba
# loads a cache only from a folder it can write), so that a container starts warm.
RUN python -c "from plant.kernels import warm_up; print(warm_up())" \
    && chown -R 10001:10001 /app/.numba_cache
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('FFSM_PORT', '8000') + '/healthz', timeout=2).status == 200 else 1)"]
CMD ["python", "-m", "service"]
