# zenloc service image: slim, non-root, healthy when the service answers its status query.
#   docker build -f docker/Dockerfile -t zenloc .      (from the repository root)
FROM python:3.11-slim

# libusb-1.0-0 and libgomp1: open3d's shared libraries; openssl: `zenloc certs`
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 openssl \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/zenloc
COPY pyproject.toml README.md ./
COPY proto proto
COPY frontends frontends
COPY graph graph
COPY maps maps
COPY pipelines pipelines
COPY formats formats
COPY evaluation evaluation
COPY client client
COPY service service
RUN pip install --no-cache-dir ".[service]" && rm -rf /root/.cache

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin zenloc
USER zenloc
WORKDIR /home/zenloc

EXPOSE 7447
# The login and TLS files come from the environment (ZENLOC_USER, ZENLOC_PASSWORD_FILE,
# ZENLOC_TLS_CA), the endpoint from ZENLOC_HEALTH_CONNECT: the check goes the way robots do.
ENV ZENLOC_HEALTH_CONNECT=tcp/127.0.0.1:7447
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 \
  CMD zenloc status --timeout 5 --connect "$ZENLOC_HEALTH_CONNECT" > /dev/null || exit 1

ENTRYPOINT ["zenloc"]
CMD ["serve", "--listen", "tcp/0.0.0.0:7447"]
