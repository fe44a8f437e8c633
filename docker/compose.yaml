# A zenoh router (TLS, logins, per-robot access rules), the zenloc service as its client and
# one robot replaying a real log as another client.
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

  service:
    <<: *image
    command: ["serve", "--mode", "client", "--connect", "tls/router:7447", "--data-dir", "/var/lib/zenloc"]
    environment:
      ZENLOC_USER: zenloc
      ZENLOC_PASSWORD_FILE: /run/secrets/zenloc.pw
      ZENLOC_TLS_CA: /run/secrets/ca.pem
      ZENLOC_HEALTH_CONNECT: tls/router:7447
    secrets: [zenloc.pw, ca.pem]
    volumes: ["maps:/var/lib/zenloc"]
    depends_on: [router]
    restart: unless-stopped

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
      service:
        condition: service_healthy

volumes:
  maps:

secrets:
  users.txt: {file: ./secrets/users.txt}
  zenloc.pw: {file: ./secrets/zenloc.pw}
  r1.pw: {file: ./secrets/r1.pw}
  ca.pem: {file: ./secrets/ca.pem}
  router.pem: {file: ./secrets/router.pem}
  router.key: {file: ./secrets/router.key}
