# One image for every vmnav service; compose.yaml picks the service by command.
FROM python:3.11-slim-bookworm
# libusb-1.0-0: open3d loads it at import; libgomp1: OpenMP runtime of open3d and scikit-learn
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 git \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY cli cli
COPY shared shared
COPY services services
RUN pip install --no-cache-dir .
ENV OMP_NUM_THREADS=1
