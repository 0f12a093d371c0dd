# syntax=docker/dockerfile:1
# Kinemesh master: studio server + console + viewer (and the batch workers, same image).
# Build: docker build -t kinemesh .      Run: see docs/deploy.md

# ---- build stage: a wheel and every dependency wheel, no compilers left in the final image ----------
FROM python:3.11-slim-bookworm AS build
WORKDIR /src
RUN python -m pip install --no-cache-dir --upgrade pip==25.3 build==1.3.0
COPY pyproject.toml README.md ./
# The console (app/static), the body model and the bundled scenarios, grids and joint maps (kinemesh_core/data)
# are package data: the wheel carries them, so the runtime stage needs nothing else from the checkout.
COPY kinemesh_core ./kinemesh_core
COPY app ./app
RUN python -m build --wheel --outdir /wheels . \
 && python -m pip wheel --no-cache-dir --wheel-dir /wheels /wheels/kinemesh-*.whl

# ---- runtime stage -----------------------------------------------------------------------------------
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends 'libusb-1.0-0=2:1.0.26-*' 'libgomp1=12.2.0-*' \
 && rm -rf /var/lib/apt/lists/*
RUN groupadd --system --gid 10001 kinemesh \
 && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/kinemesh --create-home kinemesh
COPY --from=build /wheels /wheels
RUN python -m pip install --no-cache-dir --no-index --find-links /wheels kinemesh==0.1.0 && rm -rf /wheels
COPY --chmod=0755 scripts/docker-entrypoint.sh /usr/local/bin/kinemesh-entrypoint
USER 10001:10001
WORKDIR /var/lib/kinemesh
ENV KINEMESH_DATA_DIR=/var/lib/kinemesh/data OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
VOLUME ["/var/lib/kinemesh/data"]
EXPOSE 8600
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/api/v1/health' % os.environ.get('KINEMESH_PORT', '8600'), timeout=4)"]
ENTRYPOINT ["kinemesh-entrypoint"]
CMD ["studio"]
