# One GPU server on one machine:  docker compose -f deploy/docker-compose.yaml up --build
# Needs the NVIDIA Container Toolkit on the host.
services:
  particlepose:
    image: particlepose:0.1.0
    build:
      context: ..
      dockerfile: Dockerfile
    # Appended to the image's ENTRYPOINT (particlepose serve --device auto --host 0.0.0.0 ...).
    command: ["--config", "/etc/particlepose/server.toml"]
    ports:
      - "50051:50051"
      # Metrics only to this host; put Prometheus on the same network to scrape it.
      - "127.0.0.1:9464:9464"
    volumes:
      - ./server.toml:/etc/particlepose/server.toml:ro
      # Your own objects or checkpoint, over the bundled ones:
      # - /srv/particlepose/objects:/opt/particlepose/assets/objects:ro
      # - /srv/particlepose/model:/opt/particlepose/assets/model:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    # Room for the server's grace_s (10 s) and the queue to drain after SIGTERM.
    stop_grace_period: 45s
    restart: unless-stopped
