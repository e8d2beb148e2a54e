"""``gcs-obstacles inject``: publish obstacle injection messages to a running ``gcs-guidance``
over MQTT and report the service's answer.

The service answers every message on ``<prefix>events`` with an ``injection_applied`` or
``injection_rejected`` event that carries ``digest``, the first 16 hex digits of the SHA-256
of the message bytes; we subscribe to the events before publishing and wait for the event
with our digest. Topics (see ``gcs_guidance.shell.mqtt``): ``obstacles/add`` (op add or
move), ``obstacles/remove``, ``obstacles/set``, under ``gcs/<vehicle>/`` by default.

This module keeps its own small broker-URL parser: ``virtual_obstacles`` does not import the
service's shell (docs/design.md, "Layers").
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import ssl
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal
from urllib.parse import parse_qsl, unquote, urlsplit

from virtual_obstacles.errors import InjectionError, ObstaclesError
from virtual_obstacles.injection import SetObstacles, injection_to_json, parse_injection
from virtual_obstacles.scenario import load_scenario

_PORTS = {"mqtt": 1883, "mqtts": 8883}
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off", "")


class InjectArgumentError(ObstaclesError, ValueError):
    """A bad ``inject`` argument (broker URL, message); the message names the field."""


@dataclass(frozen=True)
class BrokerAddress:
    """Where the broker is; ``password`` is hidden from ``repr``."""

    host: str
    port: int
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    insecure: bool = False

    @property
    def display(self) -> str:
        auth = f"{self.username}{':***' if self.password else ''}@" if self.username else ""
        return f"{'mqtts' if self.tls else 'mqtt'}://{auth}{self.host}:{self.port}"


def _redact(url: str) -> str:
    """``url`` with the password (everything from the user's ':' to the last '@') hidden."""
    scheme, sep, rest = url.partition("://")
    userinfo, at, tail = rest.rpartition("@")
    if sep and at and ":" in userinfo:
        return f"{scheme}://{userinfo.split(':', 1)[0]}:***@{tail}"
    return url


def _flag(text: str, name: str, shown: str) -> bool:
    value = text.strip().lower()
    if value in _TRUE or value in _FALSE:
        return value in _TRUE
    raise InjectArgumentError(f"--mqtt {shown}: {name}: expected true/false, got {text!r}")


def parse_broker_url(url: str, env: Mapping[str, str] | None = None) -> BrokerAddress:
    """``mqtt://[user[:pass]@]host[:port][/?ca_file=..&insecure=1]``; ``mqtts://`` is TLS.
    ``MQTT_USERNAME``/``MQTT_PASSWORD`` (when the URL has no user), ``MQTT_CA_FILE`` and
    ``MQTT_TLS_INSECURE`` come from ``env`` (default ``os.environ``), as for the service."""
    env = os.environ if env is None else env
    shown = _redact(url)
    try:
        parts = urlsplit(url.strip())
        port = parts.port
    except ValueError as err:
        raise InjectArgumentError(f"--mqtt {shown}: port: {err}") from None
    scheme = parts.scheme.lower()
    if scheme not in _PORTS:
        raise InjectArgumentError(
            f"--mqtt {shown}: scheme: must be mqtt:// or mqtts://, got {parts.scheme!r}"
        )
    if not parts.hostname:
        raise InjectArgumentError(f"--mqtt {shown}: host: missing")
    if parts.path not in ("", "/"):
        raise InjectArgumentError(f"--mqtt {shown}: path: must be empty, got {parts.path!r}")
    query = dict(parse_qsl(parts.query, keep_blank_values=True))
    # The service's other options (keepalive, client_id) are accepted and mean nothing here.
    unknown = sorted(set(query) - {"ca_file", "insecure", "keepalive", "client_id"})
    if unknown:
        raise InjectArgumentError(f"--mqtt {shown}: query: unknown option {unknown[0]!r}")
    tls = scheme == "mqtts"
    if parts.username is not None:
        user: str | None = unquote(parts.username)
        password = unquote(parts.password) if parts.password is not None else None
    else:
        user = env.get("MQTT_USERNAME") or None
        password = env.get("MQTT_PASSWORD") or None
    ca = query.get("ca_file") or (env.get("MQTT_CA_FILE") if tls else None) or None
    if ca is not None and not tls:
        raise InjectArgumentError(f"--mqtt {shown}: ca_file: needs mqtts:// (TLS)")
    if ca is not None and not Path(ca).is_file():
        raise InjectArgumentError(f"--mqtt {shown}: ca_file: no such file {ca!r}")
    if "insecure" in query:
        insecure = _flag(query["insecure"], "insecure", shown)
    elif tls and "MQTT_TLS_INSECURE" in env:
        insecure = _flag(env["MQTT_TLS_INSECURE"], "MQTT_TLS_INSECURE", shown)
    else:
        insecure = False
    if insecure and not tls:
        raise InjectArgumentError(f"--mqtt {shown}: insecure: needs mqtts:// (TLS)")
    return BrokerAddress(
        parts.hostname, port if port is not None else _PORTS[scheme], user, password, tls, ca,
        insecure,
    )  # fmt: skip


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


def _tls_context(address: BrokerAddress) -> ssl.SSLContext | None:
    if not address.tls:
        return None
    ctx = ssl.create_default_context(cafile=address.ca_file)
    if address.insecure:
        ctx.check_hostname = False
        ctx.verify_mode = ssl.CERT_NONE
    return ctx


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
        tls_context=_tls_context(address),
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
