# gcs-guidance fleet example: one vehicle link shared by two guidance services, each owning
# its own vehicles, on one Mosquitto broker. The SITL stub flies four vehicles of the
# flight-test scenario (MAVLink system ids 1-4, as four autopilots behind one router would
# be); guidance-a guides sysids 1-2 (as ground station 255), guidance-b sysids 3-4 (as
# ground station 254). That is how guidance scales beyond one machine: more services, each
# with its own --target-system set, on the same router and broker (README, "Several
# services, each owning a set of vehicles").
#
#   docker compose -f compose.fleet.yaml -p gcs-fleet up --build
#       (Compose v1.29: docker-compose -f compose.fleet.yaml -p gcs-fleet up --build)
#   mosquitto_sub -h localhost -u viewer -P viewer-demo -t 'gcs/#' -v
#
# Give it its own project name (-p): without one, Compose names the project after the
# directory, the same as compose.yaml's demo stack. Both publish the broker on
# 127.0.0.1:${MQTT_HOST_PORT:-1883}: run one at a time, or move this one's with
# MQTT_HOST_PORT. See docs/docker.md. The commands below are checked against the real
# command-line parsers by tests/docker (test_fleet_compose.py), tests/docker/test_engine.py
# runs the stack under a real engine, and tests/integration/test_fleet_sets.py flies the
# same wiring with real processes.
# Written for Compose v1.29 and v2 alike: no top-level `name:`.
#
# The link: the SITL listens on TCP 5760 (--master tcpin:, any number of clients, one link
# each), and each guidance service connects to it (--connect tcp:sitl:5760, reconnecting on
# its own when the SITL restarts). Every vehicle's telemetry goes to every client, as a
# router (mavlink-router, MAVProxy --out) sends every vehicle's packets to every ground
# station; each command the services send names its vehicle's target_system, and only that
# vehicle acts on it. A service hears the other's vehicles, counts their heartbeats as
# not_owned, logs each once ("sys 3 is not in --target-system 1-2: left to another service")
# and drops their packets.

# The MQTT login, as in compose.yaml. DEMO CREDENTIAL: user "gcs", password "gcs-demo", the
# guidance services' user in docker/mosquitto/passwd (docker/mosquitto/acl gives it the
# topics gcs/+/..., so every vehicle's gcs/sys<N>/); set MQTT_USERNAME / MQTT_PASSWORD in
# the shell or a .env file for another.
x-mqtt-credentials: &mqtt-credentials
  MQTT_USERNAME: ${MQTT_USERNAME:-gcs}
  MQTT_PASSWORD: ${MQTT_PASSWORD:-gcs-demo}

# sitl, guidance-a and guidance-b run the same image, built once from the Dockerfile.
x-gcs-image: &gcs-image
  build:
    context: .
  image: gcs-guidance:0.1.0

# What both guidance services share: the image, the broker login, the start order.
x-guidance: &guidance
  <<: *gcs-image
  environment: *mqtt-credentials
  depends_on:
    mosquitto:
      condition: service_healthy
    # Started is enough: the services connect over TCP and retry until the SITL listens.
    sitl:
      condition: service_started
  restart: unless-stopped

services:
  mosquitto:
    image: eclipse-mosquitto:2
    volumes:
      - ./docker/mosquitto/mosquitto.conf:/mosquitto/config/mosquitto.conf:ro
      - ./docker/mosquitto/passwd:/mosquitto/config/passwd:ro
      - ./docker/mosquitto/acl:/mosquitto/config/acl:ro
    ports:
      - "127.0.0.1:${MQTT_HOST_PORT:-1883}:1883"
    environment: *mqtt-credentials
    healthcheck:
      test:
        - CMD-SHELL
        - mosquitto_sub -h 127.0.0.1 -p 1883 -u "$$MQTT_USERNAME" -P "$$MQTT_PASSWORD" -t gcs/healthcheck -E -W 5
      interval: 10s
      timeout: 6s
      retries: 3
      start_period: 10s
    restart: unless-stopped

  sitl:
    <<: *gcs-image
    command:
      - gcs-sitl
      - --scenario
      - flight-test
      - --speedup
      - "1"
      - --vehicles
      - "4"
      - --master
      - tcpin:0.0.0.0:5760
    # The image's check watches a guidance status file, which gcs-sitl never writes.
    healthcheck:
      disable: true
    # A crash restarts the flight from the start; a clean exit (e.g. with --duration) stays down.
    restart: on-failure

  guidance-a:
    <<: *guidance
    command:
      - gcs-guidance
      - run
      - --connect
      - tcp:sitl:5760
      - --scenario
      - flight-test
      - --target-system
      - "1-2"
      - --sysid
      - "255"
      - --mqtt
      - mqtt://mosquitto:1883
      - --status-file
      - /tmp/gcs-status.json
    # Healthy while it guides both its vehicles: a fleet writes one status file per vehicle,
    # /tmp/gcs-status-sys<N>.json, and none before it hears that vehicle.
    healthcheck:
      test:
        - CMD-SHELL
        - gcs-guidance health --status-file /tmp/gcs-status-sys1.json && gcs-guidance health --status-file /tmp/gcs-status-sys2.json
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s

  guidance-b:
    <<: *guidance
    command:
      - gcs-guidance
      - run
      - --connect
      - tcp:sitl:5760
      - --scenario
      - flight-test
      - --target-system
      - "3-4"
      # Its own ground-station id: the vehicles (and guidance-a) tell the two apart.
      - --sysid
      - "254"
      - --mqtt
      - mqtt://mosquitto:1883
      - --status-file
      - /tmp/gcs-status.json
    healthcheck:
      test:
        - CMD-SHELL
        - gcs-guidance health --status-file /tmp/gcs-status-sys3.json && gcs-guidance health --status-file /tmp/gcs-status-sys4.json
      interval: 10s
      timeout: 10s
      retries: 3
      start_period: 30s
