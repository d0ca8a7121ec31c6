# Production-like stack: PostGIS, Mosquitto (TLS only, persistence on, ACL per UAV) and
# pvfleet over HTTPS. `docker compose up` builds pvfleet from this checkout; deploy/README.md
# walks through a first run (certificates, the password file, the first admin token).
# Plain ports are off: the service answers HTTPS on 8443 and the broker mqtts on 8883.
services:
  db:
    image: postgis/postgis:15-3.4
    # Autovacuum every 10 s instead of every minute: a site flown over and over rewrites
    # the same defect rows hundreds of times a second, and their dead versions slow every
    # lookup until vacuum runs (docs/RELIABILITY.md, "The dense soak").
    command: ["postgres", "-c", "autovacuum_naptime=10s"]
    environment:
      POSTGRES_USER: pvfleet
      POSTGRES_PASSWORD: ${PVFLEET_DB_PASSWORD:?set PVFLEET_DB_PASSWORD}
      POSTGRES_DB: pvfleet
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U pvfleet"]
      interval: 5s
      retries: 20

  mqtt:
    image: eclipse-mosquitto:2.0.18
    volumes:
      - ./deploy/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - ./deploy/mosquitto.acl:/mosquitto/config/mosquitto.acl:ro
      - ./deploy/passwd:/mosquitto/config/passwd:ro
      - ./deploy/certs:/mosquitto/certs:ro
      - mqttdata:/mosquitto/data
    ports:
      - "8883:8883"

  pvfleet:
    build: .
    depends_on:
      db:
        condition: service_healthy
      mqtt:
        condition: service_started
    volumes:
      - ./deploy/certs:/certs:ro
    environment:
      PVFLEET_DATABASE_URL: postgres://pvfleet:${PVFLEET_DB_PASSWORD}@db:5432/pvfleet
      PVFLEET_MQTT_URL: mqtts://pvfleet-service:${PVFLEET_MQTT_PASSWORD:?set PVFLEET_MQTT_PASSWORD}@mqtt:8883
      PVFLEET_MQTT_CA_FILE: /certs/ca.pem
      PVFLEET_MQTT_CLIENT_ID: pvfleet-1
      PVFLEET_MQTT_SHARED_GROUP: pvfleet
      PVFLEET_TLS_CERT_FILE: /certs/server.pem
      PVFLEET_TLS_KEY_FILE: /certs/server.key
      PVFLEET_LISTEN: 0.0.0.0:8443
      PVFLEET_LOG_FORMAT: json
    ports:
      - "8443:8443"
    healthcheck:
      # The image has no curl: the binary asks its own /readyz (database and broker up).
      test: ["CMD", "pvfleet", "healthcheck", "--url", "https://localhost:8443", "--ca-file", "/certs/ca.pem"]
      interval: 10s
      timeout: 6s
      retries: 5

volumes:
  pgdata:
  mqttdata:
