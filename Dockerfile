# densitrack service image: a wheel built in one stage, installed into a venv, run as non-root.
# Build: docker build -t densitrack .      Run: docker run -p 8000:8000 -v densitrack:/data densitrack
# The same image runs `densitrack serve`, `densitrack healthcheck` and the Ray nodes (`ray start`):
# see compose.yaml. EXTRAS: the wheel's extras installed (postgres: a shared job store; ray: the
# Ray executor and nodes); `--build-arg EXTRAS=` for the service alone (SQLite, local workers).
FROM python:3.11-slim AS build
ARG EXTRAS=postgres,ray
WORKDIR /src
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir --upgrade pip build
COPY pyproject.toml README.md LICENSE ./
COPY service ./service
COPY ocp ./ocp
COPY models ./models
RUN /opt/venv/bin/python -m build --wheel --outdir /dist \
 && /opt/venv/bin/pip uninstall -y build \
 && wheel=$(ls /dist/*.whl) \
 && /opt/venv/bin/pip install --no-cache-dir "${wheel}${EXTRAS:+[$EXTRAS]}"

FROM python:3.11-slim
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    DENSITRACK_HOST=0.0.0.0 \
    DENSITRACK_PORT=8000 \
    DENSITRACK_JOBS_DB=/data/jobs.sqlite3
COPY --from=build /opt/venv /opt/venv
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin densitrack \
 && mkdir /data && chown densitrack:densitrack /data
# the embedded job store (SQLite, WAL): a local volume, never a network file system; several
# containers share a PostgreSQL store instead (DENSITRACK_JOBS_URL)
VOLUME /data
USER densitrack
WORKDIR /home/densitrack
# the numba kernels (static engine, proximal splitting) compiled once into the image (a worker
# then loads them at start)
ENV NUMBA_CACHE_DIR=/home/densitrack/.cache/numba
RUN python -c "from ocp import warm_up; warm_up(threaded=True)"
# and matplotlib's font cache (the figures of job results), built once
RUN python -c "import matplotlib; matplotlib.use('Agg'); import matplotlib.pyplot"
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 CMD ["densitrack", "healthcheck"]
CMD ["densitrack", "serve"]
