# ramsd on a lab PC with real hardware: docker compose -f docker/compose.yaml up
services:
  ramsd:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    # FRI (UDP 30200) answers the robot controller with sub-millisecond latency and the
    # controller sends from its own port: host networking avoids NAT in that path.
    network_mode: host
    devices:
      - /dev/ttyUSB0:/dev/ttyUSB0      # the NDI Polaris serial port (adjust to your adapter)
    volumes:
      - ramsd-data:/var/lib/ramsd
      - ./lab.toml:/etc/ramsd/lab.toml:ro
    command: ["--config", "/etc/ramsd/lab.toml"]
    restart: unless-stopped
    stop_signal: SIGTERM
    stop_grace_period: 15s

volumes:
  ramsd-data:
