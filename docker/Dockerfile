# ramsd on a lab PC. Installs exactly as the README does (a virtualenv and `pip install -e .`).
# Build from the repository root:  docker build -f docker/Dockerfile -t ramsd .
FROM python:3.11-slim

RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/ramsd
COPY . /opt/ramsd
RUN python3 -m venv .venv && .venv/bin/pip install -q -e .

# calibrations, plans and the audit log survive the container
VOLUME ["/var/lib/ramsd"]
EXPOSE 7300/tcp 7301/udp 30200/udp

ENTRYPOINT [".venv/bin/ramsd", "--data-dir", "/var/lib/ramsd"]
# With no config every device is simulated. For the lab, mount a config and pass it:
#   docker run ... -v ./lab.toml:/etc/ramsd/lab.toml ramsd --config /etc/ramsd/lab.toml
CMD []
