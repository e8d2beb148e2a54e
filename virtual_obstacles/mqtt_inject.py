"""``gcs-obstacles inject``: publish obstacle injection messages to a running ``gcs-guidance``
over MQTT and report the service's answer.

The service answers every message on ``<prefix>events`` with an ``injection_applied`` or
``injection_rejected`` event that carries ``digest``, the first 16 hex digits of the SHA-256
of the message bytes; we subscribe to the events before publishing and wait for the event
with our digest. Topics (see ``gcs_guidance.shell.mqtt``): ``obstacles/add`` (op add or
move), ``obstacles/remove``, ``obstacles/set``, under ``gcs/<vehicle>/`` by default.

The broker URL is parsed as the service parses it, by the neutral ``mavcommon.mqtt_url``
(``virtual_obstacles`` does not import the service's shell: docs/design.md, "Layers").
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from mavcommon.mqtt_url import BrokerUrl, MqttUrlError, tls_context
from mavcommon.mqtt_url import parse_broker_url as _parse_url
from virtual_obstacles.errors import InjectionError, ObstaclesError
from virtual_obstacles.injection import SetObstacles, injection_to_json, parse_injection
from virtual_obstacles.scenario import load_scenario


class InjectArgumentError(ObstaclesError, ValueError):
    """A bad ``inject`` argument (broker URL, message); the message names the field."""


#: Where the broker is (``display`` hides the password, ``repr`` omits it).
BrokerAddress = BrokerUrl


def parse_broker_url(url: str, env: Mapping[str, str] | None = None) -> BrokerAddress:
    """``mqtt://[user[:pass]@]host[:port][/?ca_file=..&insecure=1]``; ``mqtts://`` is TLS.
    ``MQTT_USERNAME``/``MQTT_PASSWORD`` (when the URL has no user), ``MQTT_CA_FILE`` and
    ``MQTT_TLS_INSECURE`` come from ``env`` (default ``os.environ``), as for the service
    (``keepalive`` and ``client_id`` are accepted and mean nothing here)."""
    try:
        return _parse_url(url, env)
    except MqttUrlError as err:
        raise InjectArgumentError(f"--mqtt {err.shown}: {err.detail}") from None


def topic_prefix(vehicle: str, prefix: str | None) -> str:
    """``prefix`` (with a trailing '/'), else ``gcs/<vehicle>/``."""
    if prefix is not None:
        if not prefix or any(c in prefix for c in "+#"):
            raise InjectArgumentError(f"--prefix: must be non-empty without '+' or '#': {prefix!r}")
        return prefix if prefix.endswith("/") else prefix + "/"
    if not vehicle or any(c in vehicle for c in "+#/"):
        raise InjectArgumentError(
            f"--vehicle: must be non-empty without '+', '#' or '/': {vehicle!r}"
        )
    return f"gcs/{vehicle}/"


def add_message(text: str) -> tuple[str, str]:
    """(topic suffix, payload) for ``--add``: a JSON obstacle, ``op`` add (default) or move.
    Validated here, so a malformed message never reaches the service."""
    try:
        doc = json.loads(text)
    except RecursionError:
        raise InjectionError(None, "--add: invalid JSON: nested too deeply") from None
    except ValueError as err:
        raise InjectionError(None, f"--add: invalid JSON: {err}") from None
    if not isinstance(doc, dict):
        raise InjectionError(None, "--add: must be a JSON object")
    doc = {"op": "add", **doc}
    if doc["op"] not in ("add", "move"):
        raise InjectionError(doc.get("id"), f"--add: op must be add or move, got {doc['op']!r}")
    payload = json.dumps(doc)
    parse_injection(payload)  # raises InjectionError naming the id and the field
    return "obstacles/add", payload


def remove_message(obstacle_id: str) -> tuple[str, str]:
    if not obstacle_id:
        raise InjectArgumentError("--remove: the obstacle id must not be empty")
    return "obstacles/remove", json.dumps({"op": "remove", "id": obstacle_id})


def scenario_message(name: str) -> tuple[str, str]:
    """``obstacles/set`` with every obstacle of a scenario (name or TOML file)."""
    scenario = load_scenario(name)
    return "obstacles/set", injection_to_json(SetObstacles(tuple(scenario.obstacles)))


def digest(payload: bytes | str) -> str:
    """The service's ``payload_digest``: first 16 hex digits of the SHA-256 of the bytes."""
    data = payload.encode("utf-8") if isinstance(payload, str) else payload
    return hashlib.sha256(data).hexdigest()[:16]


@dataclass(frozen=True)
class InjectResult:
    outcome: Literal["applied", "rejected", "no_answer"]
    event: dict[str, Any] | None
    service_status: str | None  # the retained status seen, if any ("online"/"offline")


async def inject(
    address: BrokerAddress, prefix: str, suffix: str, payload: str, timeout_s: float
) -> InjectResult:
    """Subscribe to the answers, publish ``payload`` on ``prefix + suffix`` (QoS 1, not
    retained) and wait up to ``timeout_s`` for the matching event. Raises
    ``aiomqtt.MqttError`` if the broker cannot be reached or refuses us."""
    import aiomqtt

    data = payload.encode("utf-8")
    want = digest(data)
    status: str | None = None
    async with aiomqtt.Client(
        address.host,
        address.port,
        username=address.username,
        password=address.password,
        tls_context=tls_context(address.tls, address.ca_file, address.tls_insecure),
        timeout=max(1.0, timeout_s),
    ) as client:
        await client.subscribe([(prefix + "events", 1), (prefix + "status", 1)])
        await client.publish(prefix + suffix, data, qos=1, retain=False)
        try:
            async with asyncio.timeout(timeout_s):
                async for message in client.messages:
                    body = message.payload if isinstance(message.payload, bytes) else b""
                    if str(message.topic) == prefix + "status":
                        status = body.decode("utf-8", errors="replace")
                        continue
                    try:
                        event = json.loads(body)
                    except (ValueError, RecursionError):
                        continue
                    if not isinstance(event, dict) or event.get("digest") != want:
                        continue
                    if event.get("type") == "injection_applied":
                        return InjectResult("applied", event, status)
                    if event.get("type") == "injection_rejected":
                        return InjectResult("rejected", event, status)
        except TimeoutError:
            pass
    return InjectResult("no_answer", None, status)
