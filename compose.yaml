# vrmi for a clinic (docs/operator.md): the server, its PostgreSQL database and NATS, the
# broker that carries live frames between server instances. Set the passwords in a file
# `.env` beside this one (POSTGRES_PASSWORD=..., VRMI_MASTER_KEY=64 hex digits), keep a copy
# of the master key offline, and start with `docker compose up -d`.
services:
  vrmi:
    build: .
    image: vrmi:latest
    command:
      - --host=0.0.0.0
      - --public-host=${VRMI_PUBLIC_HOST:-localhost}
      - --data=/data
      - --database=postgresql://vrmi:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/vrmi
      - --broker=nats://nats:4222
    environment:
      VRMI_MASTER_KEY: ${VRMI_MASTER_KEY:?set VRMI_MASTER_KEY in .env (64 hex digits)}
    ports:
      - "8443:8443/tcp"
      - "8443:8443/udp"
    volumes:
      - vrmi-data:/data
    depends_on:
      postgres:
        condition: service_healthy
      nats:
        condition: service_started
    restart: unless-stopped

  postgres:
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: vrmi
      POSTGRES_DB: vrmi
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "vrmi", "-d", "vrmi"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  nats:
    image: nats:2.10
    # Reachable only from the other services: no port published.
    restart: unless-stopped

volumes:
  vrmi-data:
  postgres-data:
