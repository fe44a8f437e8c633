# A zenoh router (TLS, logins, per-robot access rules), PostgreSQL, two zenloc service hosts
# as the router's clients sharing the PostgreSQL store (a fleet: robots shared out over the
# live hosts, a killed host's robots resumed by the other), and one robot replaying a real log
# as another client. docs/deployment.md: one host (--data-dir) or many (this file).
#   docker/make-secrets.sh            (once: accounts, passwords, CA and router certificate)
#   docker compose -f docker/compose.yaml up --build
# Robots on the LAN connect to tls/<this host>:7447 with their account and secrets/ca.pem.
name: zenloc

x-image: &image
  image: zenloc:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  router:
    <<: *image
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--users", "/run/secrets/users.txt",
              "--tls-cert", "/run/secrets/router.pem", "--tls-key", "/run/secrets/router.key"]
    ports: ["7447:7447"]
    secrets: [users.txt, router.pem, router.key]
    healthcheck:
      disable: true
    restart: unless-stopped

  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: zenloc
      POSTGRES_DB: zenloc
      POSTGRES_PASSWORD_FILE: /run/secrets/store.pw
    secrets: [store.pw]
    volumes: ["store:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "zenloc", "-d", "zenloc"]
      interval: 5s
      retries: 12
    restart: unless-stopped

  service-a: &service
    <<: *image
    command: ["serve", "--mode", "client", "--connect", "tls/router:7447",
              "--store", "postgresql://zenloc@postgres:5432/zenloc", "--fleet", "--host-id", "a"]
    environment:
      ZENLOC_USER: zenloc
      ZENLOC_PASSWORD_FILE: /run/secrets/zenloc.pw
      ZENLOC_TLS_CA: /run/secrets/ca.pem
      ZENLOC_STORE_PASSWORD_FILE: /run/secrets/store.pw
      ZENLOC_HEALTH_CONNECT: tls/router:7447
    secrets: [zenloc.pw, ca.pem, store.pw]
    depends_on:
      router:
        condition: service_started
      postgres:
        condition: service_healthy
    restart: unless-stopped

  service-b:
    <<: *service
    command: ["serve", "--mode", "client", "--connect", "tls/router:7447",
              "--store", "postgresql://zenloc@postgres:5432/zenloc", "--fleet", "--host-id", "b"]

  robot:
    <<: *image
    command: ["replay", "/data/carmen/intel.clf.bz2", "--robot", "r1", "--mode", "client",
              "--connect", "tls/router:7447", "--realtime", "--no-progress"]
    environment:
      ZENLOC_USER: r1
      ZENLOC_PASSWORD_FILE: /run/secrets/r1.pw
      ZENLOC_TLS_CA: /run/secrets/ca.pem
    secrets: [r1.pw, ca.pem]
    volumes: ["${ZENLOC_DATA:-../../shared/data}:/data:ro"]
    healthcheck:
      disable: true
    depends_on:
      service-a:
        condition: service_healthy

volumes:
  store:

secrets:
  users.txt: {file: ./secrets/users.txt}
  zenloc.pw: {file: ./secrets/zenloc.pw}
  r1.pw: {file: ./secrets/r1.pw}
  ca.pem: {file: ./secrets/ca.pem}
  store.pw: {file: ./secrets/store.pw}
  router.pem: {file: ./secrets/router.pem}
  router.key: {file: ./secrets/router.key}
