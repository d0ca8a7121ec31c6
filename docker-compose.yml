# Production-like stack: PostGIS, Mosquitto (persistence on, ACL per UAV) and pvfleet.
# `docker compose up` builds pvfleet from this checkout. (There is no Docker engine on the
# development machines: this file is written for operators and is not exercised by CI.)
services:
  db:
    image: postgis/postgis:15-3.4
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
      - mqttdata:/mosquitto/data
    ports:
      - "1883:1883"

  pvfleet:
    build: .
    depends_on:
      db:
        condition: service_healthy
      mqtt:
        condition: service_started
    environment:
      PVFLEET_DATABASE_URL: postgres://pvfleet:${PVFLEET_DB_PASSWORD}@db:5432/pvfleet
      PVFLEET_MQTT_URL: mqtt://pvfleet-service:${PVFLEET_MQTT_PASSWORD:?set PVFLEET_MQTT_PASSWORD}@mqtt:1883
      PVFLEET_MQTT_CLIENT_ID: pvfleet-1
      PVFLEET_MQTT_SHARED_GROUP: pvfleet
      PVFLEET_LISTEN: 0.0.0.0:8080
      PVFLEET_LOG_FORMAT: json
    ports:
      - "8080:8080"

volumes:
  pgdata:
  mqttdata:
