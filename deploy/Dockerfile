# One image for every tta process; the entry point is `tta` (tta run <service>, tta replay, tta status, ...).
# Build from the repository root:  docker build -f deploy/Dockerfile -t tta:latest .
FROM python:3.11-slim

# open3d loads libusb-1.0 and libgomp; iproute2 for diagnosing links on the vehicle network
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 iproute2 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/tta
COPY pyproject.toml README.md LICENSE ./
COPY common ./common
COPY services ./services
COPY replay ./replay
COPY deploy ./deploy
RUN pip install --no-cache-dir . \
 && mkdir -p /var/lib/tta/map /var/lib/tta/calibration /var/lib/tta/recordings /opt/tta/certs
# numba's kernels compiled into the image (from /, so the installed package, not this source tree, is
# what gets the cache): a container starts with every service warm instead of compiling for seconds
RUN cd / && OPENBLAS_NUM_THREADS=1 python -m deploy.warm_kernels

# Zenoh TLS configs use paths relative to the working directory: mount the output of
# `tta certs --out certs` at /opt/tta/certs.
ENV TTA_LOG_LEVEL=INFO
ENTRYPOINT ["tta"]
CMD ["--help"]
