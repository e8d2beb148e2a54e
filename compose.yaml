# gcs-guidance demo stack: a Mosquitto broker, the SITL stub flying the flight-test scenario,
# and the guidance service avoiding its virtual obstacles and publishing on MQTT.
#
#   docker compose up --build        (Compose v2; with Compose v1.29: docker-compose up --build)
#   mosquitto_sub -h localhost -u viewer -P viewer-demo -t 'gcs/#' -v
#
# See docs/docker.md. The commands below are checked against the real command-line parsers
# by tests/docker, and tests/docker/test_engine.py runs the stack under a real engine.
# Written for Compose v1.29 and v2 alike: no top-level `name:` (v1 refuses it; the project
# is named after the directory, or -p NAME).

# The MQTT login, given to the services as environment variables so the password stays out
# of command lines (`docker ps`, `ps`). DEMO CREDENTIAL: user "gcs", password "gcs-demo", the
# guidance service's user in docker/mosquitto/passwd (docker/mosquitto/acl gives it its
# topics; "operator" may inject obstacles and switch avoidance, "viewer" only reads). To use
# another, regenerate that file with mosquitto_passwd and set MQTT_USERNAME / MQTT_PASSWORD
# in the shell or in a .env file.
x-mqtt-credentials: &mqtt-credentials
  MQTT_USERNAME: ${MQTT_USERNAME:-gcs}
  MQTT_PASSWORD: ${MQTT_PASSWORD:-gcs-demo}

# sitl and guidance run the same image, built once from the Dockerfile.
x-gcs-image: &gcs-image
  build:
    context: .
  image: gcs-guidance:0.1.0

services:
  mosquitto:
    image: eclipse-mosquitto:2
    volumes:
      - ./docker/mosquitto/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - ./docker/mosquitto/passwd:/mosquitto/config/passwd:ro
      - ./docker/mosquitto/acl:/mosquitto/config/acl:ro
    ports:
      # Loopback only: the broker is for this machine's mosquitto_sub / gcs-obstacles. The
      # host port is MQTT_HOST_PORT (default 1883), for machines that run a broker already.
      - "127.0.0.1:${MQTT_HOST_PORT:-1883}:1883"
    environment: *mqtt-credentials
    healthcheck:
      # Healthy once the broker accepts the demo login and a subscription (-E: exit then).
      test:
        - CMD-SHELL
        - mosquitto_sub -h 127.0.0.1 -p 1883 -u "$$MQTT_USERNAME" -P "$$MQTT_PASSWORD" -t gcs/healthcheck -E -W 5
      interval: 10s
      timeout: 6s
      retries: 3
      start_period: 10s
    restart: unless-stopped

  guidance:
    <<: *gcs-image
    command:
      - gcs-guidance
      - run
      - --connect
      - udpin:0.0.0.0:14550
      - --scenario
      - flight-test
      - --mqtt
      - mqtt://mosquitto:1883
      - --status-file
      - /tmp/gcs-status.json
    environment: *mqtt-credentials
    # The image's HEALTHCHECK (gcs-guidance health --status-file /tmp/gcs-status.json) applies.
    depends_on:
      mosquitto:
        condition: service_healthy
    restart: unless-stopped

  sitl:
    <<: *gcs-image
    command:
      - gcs-sitl
      - --scenario
      - flight-test
      - --speedup
      - "1"
      - --out
      - udp:guidance:14550
    # The image's check watches the guidance service's status file, which gcs-sitl never writes.
    healthcheck:
      disable: true
    depends_on:
      # Healthy means listening on 14550 (and the "guidance" name resolves): the vehicle's
      # first packets are not sent into the void.
      guidance:
        condition: service_healthy
    # A crash restarts the flight from the start; a clean exit (e.g. with --duration) stays down.
    restart: on-failure
