# The clinic's server in a container (docs/operator.md). Build the wheel first, in a checkout
# after `npm ci` (it packs the pages' npm files, setup.py):
#     python3.11 -m pip wheel --no-deps --no-build-isolation . -w dist
#     docker build -t vrmi .
# Every Python package is pinned by constraints.txt. torch comes from PyTorch's CPU index (a
# plain PyPI torch brings CUDA's libraries, gigabytes this server does not use).
ARG BASE=debian:bookworm-slim
FROM ${BASE}

# Open3D needs libusb and libgomp; OpenCV needs libGL and GLib, even without a screen.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      python3.11 python3.11-venv ca-certificates libusb-1.0-0 libgomp1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

# Where pip finds packages, for this build only (not kept in the image): PyPI and PyTorch's
# CPU index by default; a mirror or a folder of wheels (PIP_FIND_LINKS, PIP_NO_INDEX=1) in a
# clinic without the internet.
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_FIND_LINKS
ARG PIP_NO_INDEX
ARG PIP_TRUSTED_HOST
COPY constraints.txt /tmp/vrmi/constraints.txt
COPY dist/ /tmp/vrmi/dist/
RUN python3.11 -m venv /opt/vrmi \
 && /opt/vrmi/bin/pip install --no-cache-dir --disable-pip-version-check \
      -c /tmp/vrmi/constraints.txt /tmp/vrmi/dist/vrmi-*.whl \
 && rm -rf /tmp/vrmi

# Its own user, no login; the data (database, objects, master key, TLS) in one volume.
RUN useradd --system --uid 10001 --user-group --home-dir /data --shell /usr/sbin/nologin vrmi \
 && mkdir -p /data && chown vrmi:vrmi /data && chmod 0700 /data
USER vrmi
# VRMI_DATA_DIR: `docker exec ... vrmi clinician ...` finds the same folder as the server.
ENV PATH=/opt/vrmi/bin:$PATH HOME=/data VRMI_DATA_DIR=/data PYTHONUNBUFFERED=1
VOLUME /data
# HTTPS and WSS on TCP; the QUIC uplink on UDP, same number.
EXPOSE 8443/tcp 8443/udp

# Liveness on loopback: the certificate names the public host, not 127.0.0.1, so it is not
# checked here (a health probe carries nothing secret).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 CMD ["python", "-c", \
  "import ssl, urllib.request as u; u.urlopen('https://127.0.0.1:8443/api/health', timeout=4, context=ssl._create_unverified_context())"]

ENTRYPOINT ["vrmi", "serve"]
CMD ["--host", "0.0.0.0", "--data", "/data"]
